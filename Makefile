# The two commands that matter: `make demo` and `make test`. Both do all set-up first.
PY := .venv/bin/python
BLENDER_PY := .venv-blender/bin/python
CPP_BUILD := build/cpp

.PHONY: setup demo livelink-demo test test-py test-cpp test-blender blender-extension lint bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(PY) -m facecap demo

# rig/weights from the live chain as Live Link Face packets, the capture decoded by pylivelinkface (docs/LIVELINK.md)
livelink-demo: setup
	$(PY) -m facecap livelink-demo

test: setup test-cpp test-py test-blender

test-cpp:
	cmake -S protocol/cpp -B $(CPP_BUILD) -DCMAKE_BUILD_TYPE=Release >/dev/null
	cmake --build $(CPP_BUILD) -j 2
	ctest --test-dir $(CPP_BUILD) --output-on-failure

test-py:
	FACECAP_CPP_BUILD=$(CPP_BUILD) $(PY) -m pytest

# The Blender extension's tests run in their own environment (bpy pins numpy < 2): headless Blender, real nodes.
test-blender:
	$(BLENDER_PY) -m pytest clients/blender/tests

# The extension zip for this machine's platform (--platform all: Linux, Windows, macOS) under build/blender/.
blender-extension: setup
	$(PY) -m clients.blender.build

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

bench: setup
	$(PY) -m bench

clean:
	rm -rf build .pytest_cache .ruff_cache
