"""The networks: a member-batched GPT trunk, the return transformers and the decision
transformer."""
