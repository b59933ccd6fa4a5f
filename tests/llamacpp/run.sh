#!/usr/bin/env bash
# make test-llamacpp: label against a real llama.cpp server (llama-cpp-python's), opt-in.
#
# Uses the build of `make llm-server` (`llmppo llm build`: llama-cpp-python[server]==0.3.36
# from its sdist into its own venv outside the repo, 12-25 min on 2 cores, once), installs gguf
# into the project's venv to write a tiny random-weight model (no download), then runs
# tests/llamacpp (pytest marker `llamacpp`); the Gemma 3 270M tests run where `make
# llm-server` assembled the model. `--install-only` stops after the build.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}

"$PY" -m pipeline.cli llm build
"$PY" -c "import gguf" 2>/dev/null || "$PY" -m pip install -q "gguf>=0.10"
[ "${1:-}" = "--install-only" ] && exit 0

MPLCONFIGDIR=${TMPDIR:-/tmp}/llmppo-mpl "$PY" -m pytest -q -m llamacpp tests/llamacpp "$@"
