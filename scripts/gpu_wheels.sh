#!/usr/bin/env bash
# Download, into .whl/ (ignored by git), the wheels the GPU machine lacks for scripts/gpu_check.sh:
# its image has JAX with CUDA, Flax, Optax, orbax, h5py, rich, matplotlib and numpy (Python 3.12),
# not gymnasium, mujoco or tyro. The versions are this checkout's (its .venv); pass a Python
# version to fetch for another interpreter. Run here, where the package registry is reachable.
set -euo pipefail
cd "$(dirname "$0")/.."
PYVER="${1:-3.12}"
PY="${PYTHON:-.venv/bin/python}"
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
rm -rf .whl && mkdir -p .whl
pins=$("$PY" -m pip list --format=freeze 2>/dev/null | grep -i -E '^(gymnasium|farama-notifications|mujoco|mujoco-core|mujoco-studio|glfw|pyopengl|tyro|docstring-parser|docstring_parser|typeguard)==')
platforms=""
for n in 17 27 28 31 34 35; do platforms+=" --platform manylinux_2_${n}_x86_64"; done
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
  $platforms --platform manylinux2014_x86_64 --platform any -d .whl $pins
ls -la .whl
du -sh .whl
