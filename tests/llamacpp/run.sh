#!/usr/bin/env bash
# make test-llamacpp: label against a real llama.cpp server (llama-cpp-python's), opt-in.
#
# Installs llama-cpp-python[server]==0.3.36 from its sdist into the venv when missing
# (~25 min on 2 cores, niced so it does not starve other work), and gguf to write a tiny
# random-weight model (no download), then runs tests/llamacpp (pytest marker `llamacpp`).
# `--install-only` stops after the install.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
LLAMA_CPP_VERSION=0.3.36

if ! "$PY" -c "import sys, llama_cpp; sys.exit(llama_cpp.__version__ != '$LLAMA_CPP_VERSION')" 2>/dev/null \
   || ! "$PY" -c "import fastapi, uvicorn, sse_starlette, starlette_context, pydantic_settings" 2>/dev/null; then
  echo "test-llamacpp: building llama-cpp-python[server]==$LLAMA_CPP_VERSION from its sdist (about 25 min on 2 cores)" >&2
  # tests, examples and OpenMP off: less to build, and no libgomp thread pool fighting other jobs
  CMAKE_ARGS="-DLLAMA_BUILD_TESTS=OFF -DLLAMA_BUILD_EXAMPLES=OFF -DGGML_OPENMP=OFF" \
  CMAKE_BUILD_PARALLEL_LEVEL=${CMAKE_BUILD_PARALLEL_LEVEL:-1} \
    nice -n 19 "$PY" -m pip install --no-binary llama-cpp-python "llama-cpp-python[server]==$LLAMA_CPP_VERSION"
fi
"$PY" -c "import gguf" 2>/dev/null || "$PY" -m pip install -q "gguf>=0.10"
[ "${1:-}" = "--install-only" ] && exit 0

MPLCONFIGDIR=${TMPDIR:-/tmp}/llmppo-mpl "$PY" -m pytest -q -m llamacpp tests/llamacpp "$@"
