#!/usr/bin/env bash
# Idempotent set-up: system libraries (and headless Chromium for the browser tests), a virtual
# environment, the CPU build of torch, the package with its test and viewer extras.
# Usage: bash scripts/setup.sh        (re-running is cheap: every step checks first)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

need_apt=()
[ -e /usr/lib/x86_64-linux-gnu/libOSMesa.so.8 ] || ldconfig -p | grep -q libOSMesa.so || need_apt+=(libosmesa6)
ldconfig -p | grep -q libusb-1.0.so || need_apt+=(libusb-1.0-0)
ldconfig -p | grep -q libgomp.so || need_apt+=(libgomp1)
# headless Chromium and its driver for the browser tests (eval report, nerf view)
command -v chromium >/dev/null || need_apt+=(chromium)
command -v chromedriver >/dev/null || need_apt+=(chromium-driver)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[setup] apt-get install ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

[ -x "$VENV/bin/python" ] || { echo "[setup] creating $VENV"; "$PY" -m venv "$VENV"; }
PIP="$VENV/bin/python -m pip"
stamp="$VENV/.setup-$(cat pyproject.toml scripts/setup.sh | sha1sum | cut -c1-12)"
if [ -e "$stamp" ]; then exit 0; fi

$PIP install -q --upgrade pip
# torch: pin the CPU build that lies on this machine's disk; a bare "torch" pulls a multi-GB CUDA build.
$PIP install -q "torch==2.13.0"
# pyrender 0.1.45 pins PyOpenGL==3.1.0, whose OSMesa binding cannot create a context
# (no OSMesaCreateContextAttribs). pyproject.toml lists pyrender's real dependencies with
# PyOpenGL>=3.1.7; pyrender itself goes in with --no-deps so pip never downgrades PyOpenGL.
# the cluster extra (Ray) too, so that CI runs the tests marked `ray`
$PIP install -q -e ".[test,viewer,cluster]"
$PIP install -q --no-deps "pyrender==0.1.45"
$VENV/bin/python -c "import OpenGL, pyrender; assert tuple(int(x) for x in OpenGL.__version__.split('.')[:3]) >= (3,1,7), OpenGL.__version__"
rm -f "$VENV"/.setup-*
touch "$stamp"
echo "[setup] done: $VENV"
