#!/usr/bin/env bash
# Installs everything the tests need into ./.venv and runs all checks and tests:
# rustfmt, clippy, cargo test (Rust), ruff, the stub check, pytest (Python).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
# shellcheck disable=SC1091
source .venv/bin/activate
# Pinned, tested versions of every Python dependency.
export PIP_CONSTRAINT="$PWD/constraints.txt"
python -m pip install -q --disable-pip-version-check "maturin>=1.7,<2"

echo "== build and install (maturin develop, with the test, train, viz and ray extras)"
maturin develop -q --extras test,train,viz,ray

echo "== rust: fmt, clippy, tests"
cargo fmt --all --check
cargo clippy -q --workspace --all-targets -- -D warnings
cargo test -q -p semlaps-core

echo "== python: ruff, stubs"
ruff check -q python tests benches
ruff format -q --check python tests benches
python -m mypy.stubtest semlaps._core --allowlist .ci/stubtest-allowlist.txt

echo "== python: pytest"
set +e
python -m pytest -q tests
status=$?
set -e
# Exit code 5 means pytest collected no tests: that is a failure of the suite, not a pass.
if [ "$status" -eq 5 ]; then
    echo "pytest collected no tests" >&2
fi
exit "$status"
