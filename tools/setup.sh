#!/usr/bin/env bash
# One-shot set-up on a fresh machine that has only Python: system packages, then .venv/ with the
# project and everything it needs. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
# open3d's wheel links libusb and libgomp; pyrealsense2 needs libusb too.
for lib in libusb-1.0.so.0 libgomp.so.1; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need_apt+=("$lib")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
  else
    echo "setup: missing ${need_apt[*]}; install libusb-1.0-0 and libgomp1 as root" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ tools/setup.sh -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[test]'
  touch "$stamp"
fi
test -x .venv/bin/cell

# --- hand tracking: .venv-hands (perception area; docs/perception.md) ------------------------
# MediaPipe Hands 0.10.21 is the last wheel that bundles its TFLite models (works offline) and it
# needs numpy < 2, while the product needs numpy 2 (open3d 0.20). So it lives in its own venv and
# drivers/hands/mediapipe_worker.py runs there, talking JSON lines with the main process.
HANDS_REQ=("mediapipe==0.10.21" "numpy<2")
if [ ! -x .venv-hands/bin/python ]; then
  "$PY" -m venv .venv-hands
fi
hands_stamp=.venv-hands/.installed
if [ ! -f "$hands_stamp" ] || [ tools/setup.sh -nt "$hands_stamp" ]; then
  .venv-hands/bin/python -m pip install -q --upgrade pip
  .venv-hands/bin/python -m pip install -q "${HANDS_REQ[@]}"
  .venv-hands/bin/python -c "import mediapipe, numpy; assert mediapipe.__version__ == '0.10.21'; assert int(numpy.__version__.split('.')[0]) < 2"
  touch "$hands_stamp"
fi

# --- teach pendant browser test: Debian's Chromium + ChromeDriver (pendant area; docs/pendant.md)
# tests/test_pendant_browser.py drives /usr/bin/chromium through /usr/bin/chromedriver (selenium,
# from the test extra). Installed only when missing; needs root and apt-get.
if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
  else
    echo "setup: /usr/bin/chromium or /usr/bin/chromedriver missing; install chromium and chromium-driver as root" >&2
    exit 1
  fi
fi
