#!/usr/bin/env bash
# Sourced by scripts/install-*.sh: `apt_install NAME PACKAGE...` installs Debian packages
# with apt-get (through sudo when not root), quietly on success; on failure it prints
# apt's output and exits non-zero, naming NAME.

apt_install() {
    local name="$1"; shift
    local sudo=""
    if [ "$(id -u)" -ne 0 ]; then
        command -v sudo >/dev/null || { echo "$name: not root and no sudo: install $* by hand" >&2; exit 1; }
        sudo="sudo"
    fi
    local log
    log="$(mktemp)"
    export DEBIAN_FRONTEND=noninteractive
    if ! { $sudo apt-get update -q && $sudo apt-get install -y -q --no-install-recommends "$@"; } >"$log" 2>&1; then
        cat "$log" >&2
        rm -f "$log"
        echo "$name: apt-get failed to install $* (output above)" >&2
        exit 1
    fi
    rm -f "$log"
}
