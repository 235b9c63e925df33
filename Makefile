# `make demo` and `make test` do all set-up on a fresh machine (see scripts/bootstrap.sh).
.PHONY: setup demo test docs bench lock

setup:
	@bash scripts/bootstrap.sh

demo: setup
	.venv/bin/unrest demo --out runs/demo

test: setup
	.venv/bin/python scripts/check_lock.py
	.venv/bin/ruff check src tests benchmarks scripts/check_lock.py
	.venv/bin/ruff format --check src tests benchmarks scripts/check_lock.py
	.venv/bin/mypy
	.venv/bin/mkdocs build --strict --site-dir build/site -q
	@# pytest exits 5 when it collects nothing: say so instead of failing on it.
	@# One process per core (each test file whole in one of them), at most 4: conftest gives each
	@# one torch thread, so the processes do not oversubscribe the cores. tests/durations.py
	@# fails the run when the default tests outgrow their time budget.
	.venv/bin/pytest -n auto --maxprocesses 4 --dist loadfile || { rc=$$?; [ $$rc -eq 5 ] && echo "pytest collected no tests" || exit $$rc; }

# The documentation site (README, docs/, benchmarks/ and results/ pages) into build/site.
docs: setup
	.venv/bin/mkdocs build --strict --site-dir build/site

bench: setup
	.venv/bin/python benchmarks/run_all.py

# Move the lock on purpose: every pin to the newest release pyproject's ranges admit (or only
# PACKAGES="numpy ruff"), then re-install. Commit requirements*.txt with a word on why.
lock: setup
	.venv/bin/pip-compile --quiet --generate-hashes --all-extras --strip-extras \
	  --unsafe-package torch --no-emit-find-links --no-emit-index-url \
	  $(if $(PACKAGES),$(foreach p,$(PACKAGES),--upgrade-package $(p)),--upgrade) \
	  -o requirements.txt pyproject.toml requirements-torch.txt
	@bash scripts/bootstrap.sh
