# arm_ros: set-up, demo and tests. `make demo` and `make test` do all set-up on a fresh machine;
# re-running them re-installs nothing unless requirements.txt, setup.py or the messages changed.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BUILD := build
MSG_PKG := msg_schemas/arm_ros_msgs
MSG_SRC := $(MSG_PKG)/CMakeLists.txt $(MSG_PKG)/package.xml $(wildcard $(MSG_PKG)/msg/*.msg)

.PHONY: venv demo test bench clean browser lerobot-env

venv: $(VENV)/.pkg-stamp

$(VENV)/.deps-stamp: requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	touch $@

# The interface package: ament_cmake + rosidl, built against the ROS wheels and installed into the venv.
$(VENV)/.msgs-stamp: $(VENV)/.deps-stamp $(MSG_SRC)
	rm -rf $(BUILD)/arm_ros_msgs && mkdir -p $(BUILD)/arm_ros_msgs
	source $(VENV)/bin/activate && cd $(BUILD)/arm_ros_msgs && \
	  cmake ../../$(MSG_PKG) -DCMAKE_INSTALL_PREFIX=$(abspath $(VENV)) -DCMAKE_PREFIX_PATH=$(abspath $(VENV)) \
	    -DPython3_EXECUTABLE=$(abspath $(PY)) -DBUILD_TESTING=OFF > cmake.log && \
	  $(MAKE) -j2 > make.log && $(MAKE) install > install.log
	$(PY) -c "from arm_ros_msgs.msg import ArmReward, InterventionEvent"
	touch $@

$(VENV)/.pkg-stamp: $(VENV)/.msgs-stamp setup.py package.xml
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $@

# The main job on the bundled sample: annotate bags/ with the bundled model.
demo: venv
	$(VENV)/bin/arm annotate bags/ --preset trossen_aloha --out out/demo

# The browser test (test/labeler/test_label_ui.py) drives Debian's chromium + chromium-driver: installed when missing
# (as root, as in CI; otherwise say how, and the test skips unless CI=true).
browser:
	@if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    apt-get install -y -qq --no-install-recommends chromium chromium-driver; \
	  else echo "browser test: run 'sudo apt-get install chromium chromium-driver' to enable it"; fi; fi

# Everything but the DDS tests on two pytest-xdist workers (one per core; a file stays on one worker), then the
# DDS tests (marker `ros`) alone, serially: their live timing must hold beside one busy core (their own CPU hog),
# not beside two workers and the processes those start. DDS tests in lockstep with the sim (marker `lockstep`:
# the sim waits for the nodes at every tick, so load only slows them) run in the first part, each worker in its
# own ROS domain. Both parts run; either failing fails the target.
test: venv browser
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not ros or lockstep" test; a=$$?; \
	$(PY) -m pytest -q -m "ros and not lockstep" test; b=$$?; test $$a -eq 0 && test $$b -eq 0

bench: venv
	$(PY) bench/io_bench.py
	$(PY) bench/model_bench.py
	$(PY) bench/annotate_bench.py

# LeRobot's own environments, one per LeRobot line that test/pipeline/test_lerobot_parity.py checks the weights
# against (requirements-lerobot-<version>.txt). They live outside the clone so that fresh clones reuse them, and
# `make test` does not build them (several GB each: PyPI's torch is a CUDA build); the tests skip without them.
LEROBOT_ENVS ?= $(or $(ARM_LEROBOT_ENVS),$(HOME)/.cache/arm_ros/lerobot)
LEROBOT_VERSIONS := $(patsubst requirements-lerobot-%.txt,%,$(wildcard requirements-lerobot-*.txt))
# LeRobot >= 0.5 needs Python >= 3.12; 0.4.x runs on the project's 3.11.
LEROBOT_PY_0.4.4 ?= python3.11
LEROBOT_PY_0.6.1 ?= $(firstword $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12) python3.12)

lerobot-env: $(foreach v,$(LEROBOT_VERSIONS),$(LEROBOT_ENVS)/$(v)/.stamp)

$(LEROBOT_ENVS)/%/.stamp: requirements-lerobot-%.txt
	test -x $(@D)/bin/python || $(LEROBOT_PY_$*) -m venv $(@D)
	$(@D)/bin/python -m pip install -q --upgrade pip
	$(@D)/bin/python -m pip install -q -r $<
	$(@D)/bin/python -c "import lerobot, torch; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
	touch $@

clean:
	rm -rf $(BUILD) $(VENV)
