# Two commands do all the set-up on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# MJX on the CPU needs this flag (jax 0.10.2: 20-100x faster rollouts, same results);
# it is set where processes start, never inside the library.
export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false

.PHONY: demo test lint venv bench notebooks clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

venv: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/momobs demo --out out

lint: $(BIN)/.installed
	$(BIN)/ruff check momobs_jax tuning tests benchmarks
	$(BIN)/ruff format --check momobs_jax tuning tests benchmarks

test: lint
	$(BIN)/python -m pytest -q

# Every notebook at full size, executed and rendered (executed .ipynb + HTML) into out/notebooks/.
notebooks: $(BIN)/.installed
	$(BIN)/python -m pip install -q -e ".[test,notebooks]"
	$(BIN)/python -m ipykernel install --user --name momobs-jax >/dev/null
	mkdir -p out/notebooks
	for nb in notebooks/*.py; do \
	  name=$$(basename $$nb .py); \
	  $(BIN)/jupytext --to ipynb --output out/notebooks/$$name.ipynb $$nb && \
	  MPLBACKEND=module://matplotlib_inline.backend_inline $(BIN)/jupyter nbconvert --to notebook --execute --inplace \
	    --ExecutePreprocessor.timeout=3600 --ExecutePreprocessor.kernel_name=momobs-jax out/notebooks/$$name.ipynb && \
	  $(BIN)/jupyter nbconvert --to html out/notebooks/$$name.ipynb || exit 1; \
	done

# The CPU benchmarks (tables into out/bench/, curated in benchmarks/RESULTS.md); on a GPU
# through the device tool: `bash benchmarks/device.sh` (see its header).
bench: $(BIN)/.installed
	mkdir -p out/bench
	$(BIN)/python benchmarks/sim_cpu.py --seeds 64 | tee out/bench/sim_cpu.txt
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000,1000000 --T 1000 \
	  --numpy-max-work 2e8 --out out/bench/throughput_f32_T1000.md
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000 --T 10000 \
	  --numpy-max-work 2e8 --out out/bench/throughput_f32_T10000.md
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000,1000000 --T 1000 \
	  --x64 --numpy-max-work 2e8 --out out/bench/throughput_f64.md
	$(BIN)/python benchmarks/monte_carlo.py --gains 100 --seeds 8 --duration 2.0 \
	  --out out/bench/monte_carlo.md
	$(BIN)/python benchmarks/tuning_step.py --seeds 8 --starts 4 --out out/bench/tuning_step.md

clean:
	rm -rf $(VENV) out .pytest_cache
