"""Test-time uncertainty predictors u_psi(s) (docs/method.md §4, App. F.5).

Each maps normalised states ``[B, obs_dim]`` to a score and a certain/uncertain decision:

* ``KNNPredictor`` (``kind="kdtree"``): mean u of the k nearest dataset states (the paper's
  estimator). Uncertain when the mean exceeds eps. The neighbour search is one of the
  backends of :mod:`unrest.uncertainty.knn` (``knn_backend``), the paper's KD-tree among them.
* ``NetworkPredictor``: a small classifier trained on the segmentation's uncertain-step labels;
  the score is P(uncertain), uncertain when above 0.5.
* ``HeuristicPredictor``: one threshold per chosen state dimension, each fitted to the labels
  (a decision stump); uncertain when any stump fires.

All save as a JSON document plus safetensors arrays, and rebuild from them without pickles.
``leave_episode_out_flags`` asks a predictor about its own training states as about fresh
ones: a kNN predictor leaves each state's whole episode out of its neighbours, not only the
state (docs/method.md §5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import nn

from unrest.config import ConfigError, build
from unrest.engine.checkpoint import CheckpointError, load_module, load_tensors, save_tensors
from unrest.engine.inference import inference, model_rows
from unrest.files import atomic_write_json as write_json
from unrest.files import read_json
from unrest.models.layers import RowInvariantLinear
from unrest.uncertainty.knn import (
    FaissIVFIndex,
    HNSWIndex,
    KnnBackend,
    build_index,
    resolve_backend,
)


class UncertaintyPredictor(Protocol):
    kind: str

    def score(self, states: np.ndarray) -> np.ndarray:
        """[B, obs_dim] normalised states -> [B] uncertainty scores."""
        ...

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        """[B, obs_dim] -> [B] bool."""
        ...

    def save(self, directory: Path) -> None: ...


class KNNPredictor:
    """Mean u of the k nearest dataset states (the paper's u_psi); the search is pluggable.

    Its kind stays ``"kdtree"`` (the config value and saved files name it so), but the
    backend is chosen by ``knn_backend`` (:mod:`unrest.uncertainty.knn`): the paper's scipy
    KD-tree is one of them, and the default ``auto`` runs exact or (faiss's) IVF search.
    """

    kind = "kdtree"

    def __init__(
        self,
        states: np.ndarray,
        u: np.ndarray,
        eps: float,
        neighbours: int,
        backend: KnnBackend = "auto",
        index_path: Path | None = None,
        cells: dict[str, torch.Tensor] | None = None,
    ) -> None:
        self.states = np.ascontiguousarray(states, dtype=np.float32)  # [N, obs_dim]
        self.u = np.asarray(u, dtype=np.float32)  # [N]
        self.eps, self.k = float(eps), min(int(neighbours), len(self.u))
        self.backend = resolve_backend(backend, len(self.u))
        self.index = build_index(self.states, self.backend, self.k, index_path, cells)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def score(self, states: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float32)
        # The planner asks for the score and then the decision of the same states: answer the
        # second from the first instead of searching twice.
        if self._last is not None and np.array_equal(self._last[0], q):
            return self._last[1].copy()
        idx = self.index.query(q, self.k)
        result = np.asarray(self.u[idx].mean(axis=1), dtype=np.float64)
        self._last = (q.copy(), result)
        return result.copy()

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        return self.score(states) > self.eps

    def save(self, directory: Path) -> None:
        tensors = {"states": torch.from_numpy(self.states), "u": torch.from_numpy(self.u)}
        if isinstance(self.index, FaissIVFIndex):
            tensors.update(self.index.cells())
        save_tensors(directory / "predictor.safetensors", tensors)
        if isinstance(self.index, HNSWIndex):
            self.index.save(directory / "predictor.hnsw")
        write_json(
            directory / "predictor.json",
            {"kind": self.kind, "eps": self.eps, "neighbours": self.k, "backend": self.backend},
        )


class _Classifier(nn.Module):
    def __init__(self, obs_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            RowInvariantLinear(hidden, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: [B, obs_dim] -> [B] logits
        return self.net(x).squeeze(-1)


class NetworkPredictor:
    kind = "network"

    def __init__(self, obs_dim: int, hidden: int) -> None:
        self.obs_dim, self.hidden = obs_dim, hidden
        self.net = _Classifier(obs_dim, hidden)

    @classmethod
    def fit(
        cls, states: np.ndarray, labels: np.ndarray, hidden: int, steps: int, seed: int
    ) -> NetworkPredictor:
        """Class-balanced logistic loss, so a rare uncertain class is not ignored."""
        torch.manual_seed(seed)
        model = cls(states.shape[1], hidden)
        x = torch.from_numpy(np.asarray(states, dtype=np.float32))
        y = torch.from_numpy(np.asarray(labels, dtype=np.float32))
        pos = float(y.mean().clamp(1e-3, 1 - 1e-3))
        loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((1 - pos) / pos))
        opt = torch.optim.AdamW(model.net.parameters(), lr=1e-3)
        rng = np.random.default_rng(seed)
        model.net.train()
        for _ in range(steps):
            idx = torch.from_numpy(rng.integers(0, len(y), size=min(512, len(y))))
            loss = loss_fn(model.net(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        return model

    def score(self, states: np.ndarray) -> np.ndarray:
        """[N, obs_dim] -> [N] probabilities of an uncertain part (at least ``MIN_MODEL_ROWS``
        rows are read, so that a state's score does not depend on its batch)."""
        x = np.atleast_2d(states).astype(np.float32)
        with inference(self.net):
            logits = self.net(torch.from_numpy(x[model_rows(len(x))]))[: len(x)]
            return torch.sigmoid(logits).double().numpy()

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        return self.score(states) > 0.5

    def save(self, directory: Path) -> None:
        save_tensors(directory / "predictor.safetensors", self.net.state_dict())
        write_json(
            directory / "predictor.json",
            {"kind": self.kind, "obs_dim": self.obs_dim, "hidden": self.hidden},
        )


class HeuristicPredictor:
    kind = "heuristic"

    def __init__(
        self, dims: tuple[int, ...], thresholds: tuple[float, ...], below: tuple[bool, ...]
    ) -> None:
        self.dims, self.thresholds, self.below = dims, thresholds, below

    @classmethod
    def fit(
        cls, states: np.ndarray, labels: np.ndarray, dims: tuple[int, ...]
    ) -> HeuristicPredictor:
        """One stump per dimension (the threshold and side with the best balanced accuracy),
        then the stumps joined greedily, best first, each kept only if the OR of those kept
        so far gets more accurate: a dimension without signal is left out, not ORed in."""
        if not dims:
            raise ValueError("the heuristic predictor needs predictor.heuristic_dims")
        labels = np.asarray(labels, dtype=bool)

        def balanced_accuracy(pred: np.ndarray) -> float:
            tpr = (pred & labels).sum() / max(labels.sum(), 1)
            tnr = (~pred & ~labels).sum() / max((~labels).sum(), 1)
            return float(tpr + tnr) / 2

        stumps: list[tuple[float, int, float, bool]] = []
        for d in dims:
            if not 0 <= d < states.shape[1]:
                raise ValueError(f"heuristic dim {d} is outside 0..{states.shape[1] - 1}")
            candidates = np.unique(np.quantile(states[:, d], np.linspace(0.01, 0.99, 99)))
            best = (-1.0, d, 0.0, True)
            for thr in candidates:
                for side in (True, False):
                    score = balanced_accuracy(states[:, d] < thr if side else states[:, d] > thr)
                    if score > best[0]:
                        best = (score, d, float(thr), side)
            stumps.append(best)
        stumps.sort(key=lambda stump: -stump[0])
        kept = [stumps[0]]
        fired = cls._fire(states, *zip(*[(d, t, b) for _, d, t, b in kept], strict=True))
        for stump in stumps[1:]:
            _, d, thr, side = stump
            joined = fired | (states[:, d] < thr if side else states[:, d] > thr)
            if balanced_accuracy(joined) > balanced_accuracy(fired):
                kept.append(stump)
                fired = joined
        return cls(
            tuple(d for _, d, _, _ in kept),
            tuple(t for _, _, t, _ in kept),
            tuple(b for _, _, _, b in kept),
        )

    @staticmethod
    def _fire(
        states: np.ndarray,
        dims: tuple[int, ...],
        thresholds: tuple[float, ...],
        below: tuple[bool, ...],
    ) -> np.ndarray:
        s = np.atleast_2d(states)
        fired = np.zeros(len(s), dtype=bool)
        for d, thr, side in zip(dims, thresholds, below, strict=True):
            fired |= s[:, d] < thr if side else s[:, d] > thr
        return fired

    def score(self, states: np.ndarray) -> np.ndarray:
        return self.uncertain(states).astype(np.float64)

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        return self._fire(states, self.dims, self.thresholds, self.below)

    def save(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        write_json(
            directory / "predictor.json",
            {
                "kind": self.kind,
                "dims": list(self.dims),
                "thresholds": list(self.thresholds),
                "below": list(self.below),
            },
        )


@dataclass(frozen=True)
class _KNNDocument:
    kind: Literal["kdtree"]
    eps: float
    neighbours: int = field(metadata={"ge": 1})
    backend: KnnBackend = "kdtree"  # files written before backends: the KD-tree


@dataclass(frozen=True)
class _NetworkDocument:
    kind: Literal["network"]
    obs_dim: int = field(metadata={"ge": 1})
    hidden: int = field(metadata={"ge": 1})


@dataclass(frozen=True)
class _HeuristicDocument:
    kind: Literal["heuristic"]
    dims: tuple[int, ...]
    thresholds: tuple[float, ...]
    below: tuple[bool, ...]


_DOCUMENTS: dict[str, type] = {
    "kdtree": _KNNDocument,
    "network": _NetworkDocument,
    "heuristic": _HeuristicDocument,
}

MAX_DOCUMENT_INT = 1_000_000
"""The sanity cap on a predictor document's integers (neighbours, widths, dimensions)."""


def predictor_document(directory: Path) -> Any:
    """``predictor.json``, its every value checked (type, range, finite); nothing loaded."""
    path = directory / "predictor.json"
    doc = read_json(path, CheckpointError)
    kind = doc.get("kind") if isinstance(doc, dict) else None
    if kind not in _DOCUMENTS:
        raise CheckpointError(f"{path}: unknown predictor kind {kind!r}")
    try:
        return build(_DOCUMENTS[kind], doc, str(path), max_int=MAX_DOCUMENT_INT)
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def load_predictor(directory: Path) -> UncertaintyPredictor:
    """The predictor saved in ``directory``; its document (``predictor_document``) and its
    arrays' shapes are checked before anything is built from them."""
    path = directory / "predictor.json"
    checked = predictor_document(directory)
    if isinstance(checked, _KNNDocument):
        arrays = load_tensors(directory / "predictor.safetensors")
        states, u = arrays.get("states"), arrays.get("u")
        if states is None or u is None or states.ndim != 2 or u.shape != states.shape[:1]:
            raise CheckpointError(f"{path}: predictor.safetensors lacks states [N, D] and u [N]")
        if not (torch.isfinite(states).all() and torch.isfinite(u).all()):
            raise CheckpointError(f"{path}: predictor.safetensors holds NaN or infinite values")
        index_file = directory / "predictor.hnsw"
        return KNNPredictor(
            states.numpy(),
            u.numpy(),
            checked.eps,
            checked.neighbours,
            backend=checked.backend,
            index_path=index_file if checked.backend == "hnsw" and index_file.is_file() else None,
            cells={k: v for k, v in arrays.items() if k.startswith("ivf_")} or None,
        )
    if isinstance(checked, _NetworkDocument):
        # The weights' shapes checked against the document before the predictor is built.
        net = load_module(
            directory, "predictor", lambda: _Classifier(checked.obs_dim, checked.hidden)
        )
        predictor = NetworkPredictor(checked.obs_dim, checked.hidden)
        predictor.net = net
        return predictor
    if not len(checked.dims) == len(checked.thresholds) == len(checked.below):
        raise CheckpointError(f"{path}: dims, thresholds and below differ in length")
    return HeuristicPredictor(checked.dims, checked.thresholds, checked.below)


def other_episode_neighbours(
    predictor: KNNPredictor, states: np.ndarray, own: np.ndarray, episode_id: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The predictor's k nearest rows to each of ``states`` [M, obs_dim] among the rows of
    episodes other than ``own`` [M] (``episode_id`` [N]: the episode of each of its rows):
    ([M, k] row indices, [M, k] bool which of them count, nearest first).

    Searched in rounds: the 5k nearest rows first, then 4x as many for the rows still short
    of k other-episode rows, up to k + the length of the row's own episode, which holds k of
    them whatever the own episode's states are. Most rows end in the first round: on the
    town's data (232k states, half of a state's 5 nearest its own episode's) 50k rows take
    1.5 s against 0.9 s for the state-only search. Where no other episode comes near (walks
    that never cross) the last round reads up to k + an episode's length a row (233k states
    of 1000-step random walks: 90 s for 20k rows). A row of an episode that holds all but
    fewer than k rows keeps what the other episodes have."""
    k, n = predictor.k, len(predictor.u)
    enough = np.minimum(k + np.bincount(episode_id)[own], n)  # [M] a width that surely does
    found = np.zeros((len(states), k), dtype=np.int64)
    counts = np.zeros((len(states), k), dtype=bool)
    todo, width = np.arange(len(states)), 5 * k
    while todo.size:
        width = min(width, int(enough[todo].max()))
        idx = predictor.index.query(states[todo], width)  # [B, width]
        other = episode_id[idx] != own[todo, None]
        done = (other.sum(axis=1) >= k) | (width >= enough[todo])
        # The first k other-episode neighbours of each row, in the search's (nearest) order.
        first = np.argsort(~other[done], axis=1, kind="stable")[:, :k]
        found[todo[done]] = np.take_along_axis(idx[done], first, axis=1)
        counts[todo[done]] = np.take_along_axis(other[done], first, axis=1)
        todo, width = todo[~done], 4 * width
    return found, counts


def leave_episode_out_flags(
    predictor: Any, states: np.ndarray, index: np.ndarray, episode_id: np.ndarray
) -> np.ndarray:
    """[M] the flags of the predictor's own training states ``states`` [M, obs_dim], whose rows
    in its data are ``index`` [M], ``episode_id`` [N] the episode of each of its rows: a kNN
    predictor leaves each state's whole episode out of its neighbours. Leaving out only the
    state itself is nearly in-sample: a state's nearest dataset states are mostly its own
    episode's neighbouring steps (54% of the 5 nearest on the town's data), which share its
    labels. Other predictors are asked."""
    if not isinstance(predictor, KNNPredictor):
        return np.asarray(predictor.uncertain(states), bool)
    flags = np.empty(len(states), bool)
    for lo in range(0, len(states), 4096):
        block = slice(lo, lo + 4096)
        idx, counts = other_episode_neighbours(
            predictor, states[block], episode_id[index[block]], episode_id
        )
        u = np.where(counts, predictor.u[idx], 0.0).sum(axis=1) / np.maximum(counts.sum(1), 1)
        flags[block] = u > predictor.eps
    return flags
