#!/usr/bin/env bash
# The whole test suite: formatting, lints, every test of the workspace.
# Needs the Rust toolchain of this machine kind (cargo, rustfmt, clippy) and python3; crates come
# from crates.io, libtorch from PyPI (scripts/libtorch.sh installs it into .venv/ once).
# Idempotent: run it as often as you like.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null 2>&1; then
  echo "test.sh: cargo is not on PATH; install the Rust toolchain (rustup) first" >&2
  exit 1
fi
for comp in rustfmt clippy; do
  if ! cargo "${comp/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$comp"
  fi
done
echo "== libtorch"
./scripts/libtorch.sh
echo "== grpcio-tools (the Python client test)"
venv_py="${HEXGAIT_VENV:-$PWD/.venv}/bin/python"
if ! "$venv_py" -c "import grpc, grpc_tools" 2>/dev/null; then
  "$venv_py" -m pip install --quiet --disable-pip-version-check grpcio grpcio-tools
fi
echo "== kubernetes-validate (deploy/k8s/ checked offline against the schemas)"
if ! "$venv_py" -c "import kubernetes_validate" 2>/dev/null; then
  "$venv_py" -m pip install --quiet --disable-pip-version-check kubernetes-validate==1.37.0
fi
echo "== chromium (the dashboard's browser test)"
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
      || echo "test.sh: chromium could not be installed; the browser test will say it skipped" >&2
  elif sudo -n true 2>/dev/null; then
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
      || echo "test.sh: chromium could not be installed; the browser test will say it skipped" >&2
  else
    echo "test.sh: not root and no sudo: chromium is not installed; the browser test will say it skipped" >&2
  fi
fi
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
# In the release profile, as the tests: the build scripts (torch-sys compiles libtorch's C++
# wrapper in its own, iceoryx2 runs bindgen) and the proc macros are then built and run once for
# both, not once per profile. Code under cfg(debug_assertions) is not linted; there is none.
cargo clippy --workspace --all-targets --locked --release -- -D warnings
echo "== cargo test"
cargo test --workspace --release --locked
echo "== deploy/smoke.sh (the image and the compose cluster in real containers, about 2 minutes)"
if [ -n "${HEXGAIT_SKIP_SMOKE:-}" ]; then
  echo "test.sh: HEXGAIT_SKIP_SMOKE is set: the container smoke test SKIPPED"
elif { command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; } || [ "$(id -u)" = 0 ]; then
  deploy/smoke.sh
else
  echo "test.sh: no Docker engine and not root (podman is installed and run as root): the container smoke test SKIPPED"
fi
