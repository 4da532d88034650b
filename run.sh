#!/usr/bin/env bash
# drake_grasp: set up everything that is missing, then run a job.
#
#   ./run.sh demo [options]     the main job (see `./run.sh cli demo --help`)
#   ./run.sh test [pytest args] the test suite
#   ./run.sh setup              only set up
#   ./run.sh cli ARGS...        any drake-grasp command, e.g. ./run.sh cli models
#
# Set-up (idempotent, quick when nothing changed): finds Python 3.12+, installs the libusb-1.0
# system library Open3D needs (apt-get, as root or with sudo), creates .venv and installs the
# package with its test extras; for `test`, also Debian's Chromium (the browser tests).
# DRAKE_GRASP_PYTHON=/path/to/python3.12 overrides the search.
set -euo pipefail
cd "$(dirname "$0")"
VENV=.venv

log() { printf '[run.sh] %s\n' "$*" >&2; }

python_ok() {  # the interpreter runs and is at least 3.12
  "$@" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1
}

find_python() {
  if [ -n "${DRAKE_GRASP_PYTHON:-}" ]; then
    python_ok "$DRAKE_GRASP_PYTHON" && { echo "$DRAKE_GRASP_PYTHON"; return; }
    log "DRAKE_GRASP_PYTHON=$DRAKE_GRASP_PYTHON is not a working Python >= 3.12"; exit 1
  fi
  local c
  for c in python3.12 python3.13 python3; do
    command -v "$c" >/dev/null 2>&1 && python_ok "$c" && { command -v "$c"; return; }
  done
  # pyenv installs a python3.12 shim that only works when that version is selected.
  if command -v pyenv >/dev/null 2>&1; then
    local v
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[2-9]' | sort -V); do
      c="$(pyenv root)/versions/$v/bin/python3"
      python_ok "$c" && { echo "$c"; return; }
    done
  fi
  for c in /usr/bin/python3.12 /usr/local/bin/python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3; do
    [ -x "$c" ] && python_ok "$c" && { echo "$c"; return; }
  done
  log "no Python >= 3.12 found (drake's newest wheels need it); install one or set DRAKE_GRASP_PYTHON"
  exit 1
}

ensure_libusb() {
  if ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then return; fi
  command -v apt-get >/dev/null 2>&1 || { log "libusb-1.0 is missing and apt-get is not available: install libusb-1.0 with your package manager"; exit 1; }
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  log "installing libusb-1.0 (needed by Open3D)"
  $sudo apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq libusb-1.0-0 >/dev/null
}

ensure_chromium() {  # the browser tests open Meshcat pages in headless Chromium
  if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then return; fi
  if ! command -v apt-get >/dev/null 2>&1; then
    log "Chromium is missing and apt-get is not available: the browser tests will be skipped"; return
  fi
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  log "installing Chromium for the browser tests (first time: about a minute)"
  $sudo apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium >/dev/null
}

ensure_venv() {
  ensure_libusb
  local stamp="$VENV/.drake_grasp_installed" want
  want="$(cat pyproject.toml | sha256sum | cut -d' ' -f1)"
  if [ -x "$VENV/bin/python" ] && python_ok "$VENV/bin/python" && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then
    return
  fi
  if ! { [ -x "$VENV/bin/python" ] && python_ok "$VENV/bin/python"; }; then
    local py; py="$(find_python)"
    log "creating $VENV with $py"
    rm -rf "$VENV"
    "$py" -m venv "$VENV"
  fi
  log "installing drake_grasp and its dependencies into $VENV (first time: about a minute; log: $VENV/install.log)"
  # setuptools warns about every model folder it sees as a namespace package; keep that in the log and show
  # the log only if the installation fails.
  if ! { "$VENV/bin/python" -m pip install -q --upgrade pip && "$VENV/bin/python" -m pip install -q -e ".[test]"; } \
      > "$VENV/install.log" 2>&1; then
    cat "$VENV/install.log" >&2
    log "installation failed (the log above is in $VENV/install.log)"
    exit 1
  fi
  echo "$want" > "$stamp"
}

ensure_compiled() {
  # numba compiles the pipeline's passes on first use and caches them beside the sources; its cache follows
  # the files' modification times, and so does this stamp.
  # A fresh installation (new numba or numpy) compiles again too. Only a speed-up: when it fails, the
  # passes compile on first use and the command goes on.
  local stamp="$VENV/.drake_grasp_compiled" want
  want="$({ stat -c '%n %Y %s' drake_grasp/compiled.py drake_grasp/*/_*kernel*.py; cat "$VENV/.drake_grasp_installed"; } \
    | sha256sum | cut -d' ' -f1)"
  [ "$(cat "$stamp" 2>/dev/null)" = "$want" ] && return
  log "compiling the pipeline's numba passes (first time: about 20 s)"
  if "$VENV/bin/python" -m drake_grasp.compiled; then
    echo "$want" > "$stamp"
  else
    log "compiling ahead failed (the passes will compile on first use)"
  fi
}

cmd="${1:-demo}"
[ $# -gt 0 ] && shift
case "$cmd" in
  setup) ensure_venv; ensure_compiled ;;
  demo) ensure_venv; ensure_compiled; exec "$VENV/bin/drake-grasp" demo "$@" ;;
  test) ensure_venv; ensure_compiled; ensure_chromium; exec "$VENV/bin/python" -m pytest "$@" ;;
  cli) ensure_venv; ensure_compiled; exec "$VENV/bin/drake-grasp" "$@" ;;
  *) log "unknown job '$cmd': use demo, test, setup or cli"; exit 2 ;;
esac
