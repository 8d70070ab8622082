#!/usr/bin/env bash
# Set up a development environment from a clean clone: Debian's libusb (open3d links it),
# a virtual environment in .venv, and semslam with its dev tools installed editable.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing Debian's libusb-1.0-0 (open3d needs libusb-1.0.so.0)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: warning: libusb-1.0.so.0 is missing and this is not root; open3d will not import." >&2
    echo "setup: ask an administrator for: sudo apt-get install libusb-1.0-0" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
echo "setup: installing semslam and its dependencies into $VENV (first time: a few minutes)"
"$VENV/bin/python" -m pip install -q -e '.[dev]'
"$VENV/bin/python" -c "import open3d, gtsam, cv2, onnxruntime" \
  || { echo "setup: error: a core dependency does not import (see above)" >&2; exit 1; }
# Compile the numba kernels once, in a short-lived process: numba caches them next to the
# sources (__pycache__/*.nbi, *.nbc), so a user's first `semslam run` loads them instead of
# compiling, and does not keep the compiler's memory (a park hour's first run on a cold
# cache peaked at 548,472 KiB against 406,428 warm). A 30 s office run with the camera
# reaches 25 of the 29 kernels; the others (the optional cylinder posterior, the
# correlative matcher of wide loop searches) compile on first use.
WARM=$(mktemp -d)
trap 'rm -rf "$WARM"' EXIT
echo "setup: compiling semslam's kernels (a 30 s simulated run, once; about 40 s)"
"$VENV/bin/semslam" simulate office --duration 30 --seed 3 --out "$WARM/run" -q \
  && "$VENV/bin/semslam" run "$WARM/run" -q --out "$WARM/map" \
  || { echo "setup: error: the warm-up run failed (see above)" >&2; exit 1; }
echo "setup: ready ($VENV)"
