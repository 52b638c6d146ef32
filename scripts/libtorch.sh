#!/usr/bin/env bash
# Installs libtorch for tch (PyPI torch==2.13.0, the version tch 0.26 expects) into .venv/ at the
# repository root, once. Idempotent: a second run only checks the installed version. It links
# .libtorch -> the torch package folder (include/ and lib/), which .cargo/config.toml gives to
# torch-sys as LIBTORCH, and prints the torch lib folder on its last line.
#
# Override the folder with HEXGAIT_VENV, the version with HEXGAIT_TORCH_VERSION.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${HEXGAIT_VENV:-$root/.venv}"
want="${HEXGAIT_TORCH_VERSION:-2.13.0}"
py="$venv/bin/python"

have_torch() {
  [ -x "$py" ] && "$py" -c "import torch, sys; sys.exit(0 if torch.__version__.split('+')[0] == '$want' else 1)" 2>/dev/null
}

if ! have_torch; then
  echo "libtorch.sh: installing torch==$want into $venv (about 4.7 GB, a few minutes)" >&2
  if [ ! -x "$py" ]; then
    python3 -m venv "$venv"
  fi
  "$py" -m pip install --quiet --disable-pip-version-check "torch==$want"
  have_torch || { echo "libtorch.sh: torch $want did not import after install" >&2; exit 1; }
fi
torch_dir="$("$py" -W ignore -c "import torch, os; print(os.path.dirname(torch.__file__))" 2>/dev/null)"
# A stable name for the build: .cargo/config.toml points LIBTORCH at $root/.libtorch.
if [ "$(readlink "$root/.libtorch" 2>/dev/null)" != "$torch_dir" ]; then
  ln -sfn "$torch_dir" "$root/.libtorch"
fi
echo "$torch_dir/lib"
