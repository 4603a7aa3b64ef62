#!/usr/bin/env bash
# One-shot set-up on a fresh machine that has only Python: system packages, then .venv/ with the
# project and everything it needs. Idempotent: a second run only checks.
#
# Three independent parts run at the same time (most of their wall time is download, unpacking
# and byte-compiling, one core each): the system packages (apt), .venv/ (the project) and
# .venv-hands/ (MediaPipe). Each part writes its own log; if any part fails, setup prints that
# part's log and exits non-zero after all parts have ended.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# --- system packages (apt): one update and one install for everything missing ---------------
apt_part() {
  local pkgs=() missing=()
  # open3d's wheel links libusb and libgomp; pyrealsense2 needs libusb too (grep reads all of
  # ldconfig's output: grep -q could end the pipe early and, under pipefail, report a miss).
  for lib in libusb-1.0.so.0:libusb-1.0-0 libgomp.so.1:libgomp1; do
    ldconfig -p 2>/dev/null | grep -F "${lib%%:*}" >/dev/null || { pkgs+=("${lib#*:}"); missing+=("${lib%%:*}"); }
  done
  # tests/test_pendant_browser.py drives /usr/bin/chromium through /usr/bin/chromedriver (selenium,
  # from the test extra): Debian's Chromium + ChromeDriver (pendant area; docs/pendant.md).
  if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then
    pkgs+=(chromium chromium-driver)
    missing+=(/usr/bin/chromium /usr/bin/chromedriver)
  fi
  [ ${#pkgs[@]} -eq 0 ] && return 0
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${pkgs[@]}" >/dev/null
  else
    echo "setup: missing ${missing[*]}; install ${pkgs[*]} as root" >&2
    return 1
  fi
}

# --- .venv: the project with its test extra ----------------------------------------------------
# Each venv installs with uv (pip-installed into the venv first, from the same index): it
# downloads, unpacks and byte-compiles in parallel where pip does one package after the other.
# Session 18, a scratch clone, each tool with its own empty cache, same hour at load 7-13: the
# main venv 702 -> 496 s wall (110 -> 91 s CPU), MediaPipe's 598 -> 244 s (83 -> 52 s CPU); the
# same packages resolve (pip freeze identical but for uv itself; uv reads none of pip's own
# configuration, so it takes them from PyPI, not this machine's local wheel folders). --compile-bytecode: every
# installed module is byte-compiled now, as pip does, so no test process compiles one.
UV_FLAGS=(--quiet --compile-bytecode)
uv_install() {  # uv_install VENV ARGS...: uv into VENV (by pip), then ARGS into VENV (by uv)
  local venv=$1; shift
  [ -x "$venv/bin/uv" ] || "$venv/bin/python" -m pip install -q uv
  "$venv/bin/uv" pip install "${UV_FLAGS[@]}" --python "$venv/bin/python" "$@"
}

main_part() {
  if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
  fi
  # the project's own byte code, written once: pip compiles site-packages, but the editable
  # install's cell/ and drivers/ are otherwise compiled again by every process (every `cell
  # serve` of the tests) where PYTHONDONTWRITEBYTECODE is set
  .venv/bin/python -m compileall -q cell drivers tests tools >/dev/null
  local stamp=.venv/.installed
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ tools/setup.sh -nt "$stamp" ]; then
    uv_install .venv -e '.[test]'
    # numba's kernels, the built-in part's sphere/CoACD caches: compiled now on both cores
    # instead of by the first test or `cell serve` on one (tools/warm_caches.py; never fails)
    .venv/bin/python tools/warm_caches.py
    touch "$stamp"
  fi
  test -x .venv/bin/cell
}

# --- hand tracking: .venv-hands (perception area; docs/perception.md) ------------------------
# MediaPipe Hands 0.10.21 is the last wheel that bundles its TFLite models (works offline) and it
# needs numpy < 2, while the product needs numpy 2 (open3d 0.20). So it lives in its own venv and
# drivers/hands/mediapipe_worker.py runs there, talking JSON lines with the main process.
HANDS_REQ=("mediapipe==0.10.21" "numpy<2")
hands_part() {
  if [ ! -x .venv-hands/bin/python ]; then
    "$PY" -m venv .venv-hands
  fi
  local stamp=.venv-hands/.installed
  if [ ! -f "$stamp" ] || [ tools/setup.sh -nt "$stamp" ]; then
    uv_install .venv-hands "${HANDS_REQ[@]}"
    .venv-hands/bin/python -c "import mediapipe, numpy; assert mediapipe.__version__ == '0.10.21'; assert int(numpy.__version__.split('.')[0]) < 2"
    touch "$stamp"
  fi
}

logs=$(mktemp -d "${TMPDIR:-/tmp}/cell-setup.XXXXXX")
trap 'rm -rf "$logs"' EXIT
parts=(apt main hands)
pids=()
for part in "${parts[@]}"; do
  ( set -euo pipefail; "${part}_part" ) >"$logs/$part.log" 2>&1 &
  pids+=($!)
done
failed=()
for i in "${!parts[@]}"; do
  rc=0
  wait "${pids[$i]}" || rc=$?
  if [ "$rc" -ne 0 ]; then
    failed+=("${parts[$i]}")
    echo "setup: part '${parts[$i]}' failed (exit $rc); its output:" >&2
  fi
  cat "$logs/${parts[$i]}.log" >&2  # warnings of a part that succeeded are shown too
done
if [ ${#failed[@]} -gt 0 ]; then
  echo "setup: FAILED: ${failed[*]}" >&2
  exit 1
fi
