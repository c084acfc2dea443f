#!/usr/bin/env bash
# Install wasd-sim from scratch on a Debian machine (idempotent; quick when already installed):
#   - Debian packages for headless EGL rendering (Mesa llvmpipe): libegl1 libegl-mesa0 libgl1-mesa-dri
#   - a virtualenv (default <repo>/.venv-sim, override with WASD_SIM_VENV)
#   - pip install -e python/wasd-sim[test] with pinned LIBERO / robosuite / MuJoCo versions
# Usage: bash python/wasd-sim/install.sh            (then: .venv-sim/bin/python -m pytest python/wasd-sim/tests)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
VENV="${WASD_SIM_VENV:-$ROOT/.venv-sim}"
PY="${PYTHON:-python3}"
T0=$(date +%s)

SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

# 1. Debian packages (only the missing ones; apt-get update only when something is missing)
APT_PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri)
if ! "$PY" -c "import venv, ensurepip" >/dev/null 2>&1; then
  APT_PKGS+=(python3-venv)
fi
missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "[wasd-sim] apt-get install ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# 2. virtualenv
if [ ! -x "$VENV/bin/python" ]; then
  echo "[wasd-sim] creating venv $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
fi

# 3. the package and its pinned dependencies (skipped when pyproject.toml is unchanged)
STAMP="$VENV/.wasd-sim-installed"
WANT="$(sha256sum "$HERE/pyproject.toml" | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null || true)" != "$WANT" ] || \
   ! "$VENV/bin/python" -c "import wasd_sim, mujoco, robosuite, libero.libero; assert mujoco.__version__ == '3.17.0'" >/dev/null 2>&1; then
  # the installed venv is 2.2 GB (du -sh .venv-sim, 2026-12-17); 3 GiB leaves room for the wheels pip downloads
  "$ROOT/scripts/check-disk.sh" 3 "$VENV" "the simulation venv"
  echo "[wasd-sim] pip install -e $HERE[test]"
  "$VENV/bin/pip" install -q -e "$HERE[test]"
  echo "$WANT" > "$STAMP"
fi

mkdir -p "$ROOT/.libero-config"
echo "[wasd-sim] ready: $VENV ($(( $(date +%s) - T0 )) s)"
