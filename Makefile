# Two commands do everything on a fresh clone: `make test` and `make demo`.
# Both bootstrap the environment first (idempotent, fast when nothing changed).
PY := .venv/bin/python

.PHONY: setup test demo bench clean

setup:
	@bash scripts/setup_env.sh

test: setup
	$(PY) -m pytest -q

demo: setup
	$(PY) scripts/demo.py --out out/demo

bench: setup
	$(PY) -m pip install -q -r requirements-bench.txt
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf build install out
