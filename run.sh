#!/usr/bin/env bash
# fgnss bootstrap: creates .venv, installs fgnss and the system library open3d needs, then runs
#   ./run.sh demo [--out DIR]     the demo (fgnss demo)
#   ./run.sh test [pytest args]   the test suite (slow tests included)
#   ./run.sh bench                the benchmarks in tools/
#   ./run.sh fgnss ARGS...        any fgnss command
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}

ensure_libusb() {
    if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then return; fi
    echo "bootstrap: installing libusb-1.0 (needed by open3d)" >&2
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    elif command -v sudo >/dev/null 2>&1; then
        sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "error: libusb-1.0 is missing; install it (Debian: apt-get install libusb-1.0-0)" >&2
        exit 1
    fi
}

ensure_venv() {
    if [ ! -x .venv/bin/python ]; then
        echo "bootstrap: creating .venv" >&2
        "$PY" -m venv .venv
    fi
    local stamp=.venv/.fgnss-installed
    local want
    want=$(sha256sum pyproject.toml | cut -d' ' -f1)
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        echo "bootstrap: installing fgnss and its dependencies into .venv" >&2
        .venv/bin/python -m pip install -q --upgrade pip >/dev/null
        # a path-entry editable install: setuptools' default import finder for a flat layout
        # costs 25 ms at every start (a third of `fgnss --help`); plain -e where compat is gone
        .venv/bin/python -m pip install -q -e '.[dev]' --config-settings editable_mode=compat \
            2>/dev/null || .venv/bin/python -m pip install -q -e '.[dev]'
        echo "$want" > "$stamp"
    fi
    # bytecode for fgnss's own modules (pip compiles only what it installs; with
    # PYTHONDONTWRITEBYTECODE set every run would compile them again: 0.15 s a start)
    .venv/bin/python -m compileall -q fgnss >/dev/null || true
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
    demo)  ensure_libusb; ensure_venv; exec .venv/bin/fgnss demo "$@" ;;
    test)  ensure_libusb; ensure_venv; exec .venv/bin/python -m pytest "$@" ;;
    bench) ensure_libusb; ensure_venv; exec .venv/bin/python tools/bench.py "$@" ;;
    fgnss) ensure_libusb; ensure_venv; exec .venv/bin/fgnss "$@" ;;
    *) sed -n '2,7p' "$0"; exit 2 ;;
esac
