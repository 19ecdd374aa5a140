# lb_consensus: one-command set-up, tests, demo. `make help` lists the targets.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMPS := $(VENV)/.lb_stamps
# Each test run gets its own DDS domain unless the caller chose one (0-101 are valid).
ifndef ROS_DOMAIN_ID
ROS_DOMAIN_ID := $(shell echo $$(( ($$$$ % 90) + 10 )))
endif
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# Every message field type-checked when set (rosidl): a wrong type fails in a test, not as
# an assert() in a debug build of the messages (colcon's default) or garbage in a release one.
export ROS_PYTHON_CHECK_FIELDS ?= 1
PYTEST_ARGS ?=

MSG_SOURCES := msg_defs/CMakeLists.txt msg_defs/package.xml $(wildcard msg_defs/msg/*.msg) \
	$(wildcard msg_defs/srv/*.srv) $(wildcard msg_defs/action/*.action) \
	scripts/build_msgs.py
PKG_SOURCES := setup.py setup.cfg package.xml

.PHONY: help setup test test-stress demo colcon-check clean lock bench-sim bench-ros bench-analyze paper \
	faults soak security-check bench-twin bench-work demo-work

help:
	@echo 'make setup         create $(VENV) (pinned), build lb_consensus_msgs, install the package'
	@echo 'make test          set up if needed, then run the tests (isolated ROS_DOMAIN_ID)'
	@echo 'make test-stress   the tests (STRESS_TESTS=...) STRESS_N times with every core busy'
	@echo 'make demo          set up, run six agents over DDS with a bag, analyse it (runs/demo/)'
	@echo 'make demo-work     six agents hash and compress generated files (real jobs), report (runs/demo-work/)'
	@echo 'make colcon-check  a plain clone built with colcon; the demo run from its install space'
	@echo 'make bench-sim     simulator benchmark (JSON on stdout, also runs/bench/sim.json)'
	@echo 'make bench-ros     agents over DDS vs a bare rclpy ring (JSON, also runs/bench/ros.json)'
	@echo 'make bench-analyze bag analysis of 10^6 messages (JSON, also runs/bench/analyze.json)'
	@echo 'make bench-twin    DDS ensembles against the simulator and the averaged model (JSON, ~25 min)'
	@echo 'make bench-work    real jobs on sleep workers: consensus vs central dispatcher, stealing, none (JSON, ~20 min)'
	@echo 'make paper         the paper results as figures and numbers (runs/paper/)'
	@echo 'make faults        crash, partition, loss, restart and real-job scenarios over DDS (JSON, runs/faults/)'
	@echo 'make security-check  the keystore against a Fast DDS with DDS Security (Debian 2.9, unpacked)'
	@echo 'make soak          30 min of arrivals on 16 agents: memory and ledger (JSON, runs/bench/)'
	@echo 'make clean         remove $(VENV), build and run outputs'

setup: $(STAMPS)/pkg

$(STAMPS)/venv:
	@scripts/check_prereqs.sh $(PYTHON)
	@echo 'setup: creating $(VENV) with $(PYTHON)'
	$(PYTHON) -m venv $(VENV)
	@mkdir -p $(STAMPS) && touch $@

$(STAMPS)/deps: requirements.lock $(STAMPS)/venv
	@echo 'setup: installing pinned dependencies (requirements.lock)'
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.lock
	@touch $@

$(STAMPS)/msgs: $(MSG_SOURCES) $(STAMPS)/deps
	@scripts/check_prereqs.sh $(PYTHON)
	@echo 'setup: building lb_consensus_msgs (cmake) into $(VENV)'
	$(PY) scripts/build_msgs.py
	@touch $@

$(STAMPS)/pkg: $(PKG_SOURCES) $(STAMPS)/msgs
	@echo 'setup: installing lb_consensus (editable) into $(VENV)'
	$(PY) -m pip install --disable-pip-version-check -q --no-deps --no-build-isolation -e .
	@touch $@
	@echo 'setup: done'

test: setup
	@echo "test: ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) ROS_AUTOMATIC_DISCOVERY_RANGE=$$ROS_AUTOMATIC_DISCOVERY_RANGE"
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) $(PY) -m pytest $(PYTEST_ARGS)

# The suite, or a subset (STRESS_TESTS='test/nodes/test_system.py -k ledger'), STRESS_N times
# in a row beside one busy loop per core (STRESS_BUSY to change); logs in runs/stress/.
STRESS_N ?= 1
STRESS_BUSY ?= $(shell nproc)
STRESS_TESTS ?=
test-stress: setup
	scripts/test_stress.sh -n $(STRESS_N) -b $(STRESS_BUSY) -- $(STRESS_TESTS)

# The main job: the six-node scenario over DDS (jobs moved between agent processes),
# recorded, then analysed against the theory. Output: runs/demo/ (report.html, report.md).
DEMO_DURATION ?= 40
demo: setup
	rm -rf runs/demo && mkdir -p runs/demo
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) $(VENV)/bin/lb-launch config/six_node.yaml --mode jobs \
	  --duration $(DEMO_DURATION) --bag runs/demo/bag
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/lb-analyze runs/demo/bag --out runs/demo --eps 1 10 100

# Real work: six agents with command workers (sha256sum, gzip) on files it generates, the
# jobs submitted with lb-submit, the bag analysed (job timeline, utilisation, sojourn) into
# runs/demo-work/report/. About a minute. DEMO_WORK_ARGS='--jobs 400' to change.
demo-work: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) $(PY) scripts/demo_work.py --out runs/demo-work $(DEMO_WORK_ARGS)

colcon-check: setup
	@echo 'colcon-check: installing colcon (requirements-colcon.lock)'
	@set -o pipefail; $(PY) -m pip install --disable-pip-version-check -q -r requirements-colcon.lock \
	  2>&1 | { grep -v "^WARNING: Location '.*' is ignored: it is neither a file nor a directory" || true; }
	scripts/colcon_check.sh $(VENV)

bench-sim: setup
	OPENBLAS_NUM_THREADS=1 $(PY) bench/bench_sim.py --out runs/bench/sim.json

# Real jobs on six sleep workers over DDS: consensus balancing against no redistribution, a
# central dispatcher, work stealing and the lower bound; submit latency and throughput.
# JSON on stdout (a `targets` object), runs/bench/work.{json,png}. About 20 minutes.
bench-work: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) $(PY) bench/bench_work.py --out runs/bench/work.json

# The fault scenarios over real DDS (the partition needs root for network namespaces):
# a JSON table on stdout, runs/faults/faults.{json,md,png}. About 9 minutes.
faults: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) OPENBLAS_NUM_THREADS=1 $(VENV)/bin/lb-faults --out runs/faults $(FAULTS_ARGS)

# The SROS2 keystore (scripts/make_keystore.py) against a security-enabled Fast DDS: Debian's
# 2.9 packages unpacked into .venv/secure-fastdds (this venv's Fast DDS has no security).
security-check: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) scripts/secure_fastdds.sh $(abspath $(VENV))/secure-fastdds $(PY)

# 30 minutes (SOAK_ARGS='--minutes M' to change) of steady arrivals on 16 agents.
soak: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) OPENBLAS_NUM_THREADS=1 $(PY) bench/soak.py --out runs/bench/soak.json $(SOAK_ARGS)

bench-ros: setup
	OPENBLAS_NUM_THREADS=1 $(PY) bench/bench_ros.py --out runs/bench/ros.json

bench-analyze: setup
	OPENBLAS_NUM_THREADS=1 $(PY) bench/bench_analyze.py --out runs/bench/analyze.json

# DDS ensembles (lb-launch --replicas) analysed against the simulator's ensemble and the
# averaged model (lb-analyze): issue 14's targets, as JSON. About 25 minutes.
bench-twin: setup
	ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) OPENBLAS_NUM_THREADS=1 $(PY) bench/bench_twin.py --out runs/bench/twin.json $(TWIN_ARGS)

paper: setup
	OPENBLAS_NUM_THREADS=1 $(PY) -m lb_consensus.cli.paper --out runs/paper

# Rebuild requirements.lock from requirements.in in a scratch venv (needs the registry).
lock:
	rm -rf /tmp/lb_lock_venv && $(PYTHON) -m venv /tmp/lb_lock_venv
	/tmp/lb_lock_venv/bin/pip install -q -r requirements.in
	( sed -n '1,2p' requirements.lock; /tmp/lb_lock_venv/bin/python scripts/freeze_lock.py ) > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) build install log runs .pytest_cache *.egg-info
