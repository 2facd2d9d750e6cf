# arm_ros: set-up, demo and tests. `make demo` and `make test` do all set-up on a fresh machine;
# re-running them re-installs nothing unless requirements.txt, setup.py or the messages changed.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BUILD := build
MSG_PKG := msg_schemas/arm_ros_msgs
MSG_SRC := $(MSG_PKG)/CMakeLists.txt $(MSG_PKG)/package.xml $(wildcard $(MSG_PKG)/msg/*.msg)

.PHONY: venv demo test bench clean browser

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

test: venv browser
	$(PY) -m pytest -q test

bench: venv
	$(PY) bench/io_bench.py
	$(PY) bench/model_bench.py
	$(PY) bench/annotate_bench.py

clean:
	rm -rf $(BUILD) $(VENV)
