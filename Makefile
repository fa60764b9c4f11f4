# Two commands reproduce the paper: `make all` (pipeline, PROFILE=quick|small|paper) and `make test`.
PROFILE ?= small
FAMILY ?=
WORKERS ?=
PORT ?=
CONNECT ?= tcp/127.0.0.1:$(or $(PORT),7447)
TOKEN ?=
QUICK ?=
STORE ?= .hwm
VENV := .venv
HWM := $(VENV)/bin/hwm
export MUJOCO_GL ?= egl
export HWM_STORE ?= $(STORE)
STAMP := $(VENV)/.installed

TRIALS ?= docs/trials/handwritten.json
FAMILY_ONLY = $(if $(FAMILY),--family $(FAMILY))  # the families: section of pipeline.yaml

.PHONY: all analyses setup test report bench worker clean status explain help handwritten
help:
	@echo "make all [PROFILE=quick|small|seeds|paper] [WORKERS=N]  run the pipeline, then the reports (seeds: small + 2 more Push-T training seeds)"
	@echo "         [PORT=P]                                 coordinator port (default: a free one)"
	@echo "         [FAMILY=maze|pusht|franka]               one experiment family only (pipeline.yaml families:; default: all)"
	@echo "make analyses [PROFILE=...] [WORKERS=N]           the §5 analyses (maze, Push-T) over make all's models -> reports/analyses/"
	@echo "make test                                         run the test suite"
	@echo "make report                                       rebuild reports/ from stored results"
	@echo "make bench [QUICK=1]                              benchmarks -> reports/bench/*.json (QUICK: seconds)"
	@echo "make handwritten [TRIALS=F]                       the same models on hand-written trials -> reports/handwritten/"
	@echo "make worker CONNECT=tcp/HOST:7447 TOKEN=FILE      join a run as a worker (FILE: a copy of its run token)"
	@echo "make explain / make status [PROFILE=...]          what would run and why / what ran (default: last profile)"
	@echo "make clean                                        remove caches (the store only if you confirm)"

$(STAMP): pyproject.toml scripts/setup.sh
	./scripts/setup.sh
	@touch $@

setup: $(STAMP)

all: $(STAMP)
	$(HWM) run --profile $(PROFILE) $(if $(WORKERS),--workers $(WORKERS)) $(if $(PORT),--port $(PORT)) $(FAMILY_ONLY)

# The analyses (an optional family): their own trainings and sweeps, the maze's and Push-T's models of `make all` reused
analyses: $(STAMP)
	$(HWM) run --profile $(PROFILE) $(if $(WORKERS),--workers $(WORKERS)) $(if $(PORT),--port $(PORT)) --family analyses

# The trained models are reused (same keys); only the trials, the sweep and the report run again.
handwritten: $(STAMP)
	$(HWM) run --profile $(PROFILE) $(if $(PORT),--port $(PORT)) --set trials.file=$(TRIALS) --only report --publish-dir reports/handwritten

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -p no:cacheprovider

# PROFILE=... given (command line or environment), else the profile of the last `make all`
GIVEN_PROFILE = $(if $(filter command line environment,$(origin PROFILE)),--profile $(PROFILE))

report: $(STAMP)
	$(HWM) report $(GIVEN_PROFILE)

explain: $(STAMP)
	$(HWM) explain $(GIVEN_PROFILE)

status: $(STAMP)
	$(HWM) status $(GIVEN_PROFILE)

bench: $(STAMP)
	@mkdir -p reports/bench
	@for b in bench/bench_*.py; do echo "== $$b"; $(VENV)/bin/python $$b $(if $(QUICK),--quick) || exit 1; done

worker: $(STAMP)
	$(HWM) worker --connect $(CONNECT) $(if $(TOKEN),--token-file $(TOKEN))

clean:
	rm -rf .pytest_cache build *.egg-info
	find . -name __pycache__ -type d -not -path "./$(VENV)/*" -prune -exec rm -rf {} +
	@if [ -d "$(STORE)" ]; then \
	  printf "delete the artifact store $(STORE) (all computed results)? [y/N] "; read ans; \
	  if [ "$$ans" = y ]; then rm -rf "$(STORE)"; echo "deleted $(STORE)"; else echo "kept $(STORE)"; fi; \
	fi
