# Two commands a fresh machine needs: `make demo` and `make test`. Both create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup system-deps demo test test-fast lint format bench clean

setup: $(STAMP)

# torch is installed first and by exact pin: pip then takes the CPU wheel on this machine's
# disk instead of resolving a multi-GB CUDA build for the unpinned request of a dependency.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# The main job, end to end at the tutorial's scale (docs/tutorial.md sections 7-11, the same
# commands; see README for its wall time): author -> record -> clone -> refine under the
# retention constraint -> rerun recording -> retention report, alone and behind the shield ->
# the headline table, checked against the tutorial's.
# Outputs land in $(DEMO)/. The full-scale runs (1M steps, paper-sized training) are in docs/results.md.
DEMO ?= out/demo
demo: $(STAMP)
	$(BIN)/opfor validate behaviors/*.yaml arenas/*.yaml
	$(BIN)/opfor run behaviors/killbox_fsm.yaml --episodes 5 --seed 0
	rm -rf $(DEMO)
	$(BIN)/opfor record behaviors/killbox_fsm.yaml --out $(DEMO)/fsm-small --steps 400000 --workers 2
	$(BIN)/opfor clone $(DEMO)/fsm-small --policy mlp-fs --out $(DEMO)/clone --epochs 5 \
		--dagger 1 --dagger-episodes 30 --dagger-epochs 2
	# PPO under the reload-on-forward constraint (docs/refinement.md); exit 3 would mean that no
	# evaluation point kept the rule: the run is written anyway and the demo goes on.
	$(BIN)/opfor refine $(DEMO)/clone --out $(DEMO)/refined --steps 30000 --retain 'reload-on-forward>=0.95' \
		--bc-strength 0.5 --eval-every 10000 --eval-episodes 50 --final-episodes 10 || [ $$? -eq 3 ]
	$(BIN)/opfor inspect behaviors/killbox_fsm.yaml --compare $(DEMO)/refined --episodes 1 --out $(DEMO)/compare.rrd
	# exit 3 means a retention rule failed: the report says which, and the table below shows it.
	$(BIN)/opfor retention $(DEMO)/refined --behavior behaviors/killbox_fsm.yaml --against $(DEMO)/clone \
		--episodes 20 --out $(DEMO)/report || [ $$? -eq 3 ]
	# The refined policy as `opfor export --shield reload-on-forward` ships it.
	$(BIN)/opfor retention $(DEMO)/refined --behavior behaviors/killbox_fsm.yaml --shield reload-on-forward \
		--episodes 20 --out $(DEMO)/report-shielded || [ $$? -eq 3 ]
	@$(BIN)/python tools/headline.py $(DEMO)/report $(DEMO)/report-shielded $(DEMO)/compare.rrd --expect docs/tutorial.md

# Graphviz draws `opfor show --format svg|png` (Debian's package): installed here when we are root
# (CI is), else a note; its tests skip without it.
system-deps:
	@command -v dot >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
		&& apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq graphviz >/dev/null; } \
		|| echo "note: install graphviz (apt-get install graphviz) for opfor show --format svg|png"

test: $(STAMP) system-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -n 2

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	for b in arena behaviors record clone refine retention inspection threads inputs inference col; do $(BIN)/python tools/bench/$$b.py || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
