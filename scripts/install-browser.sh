#!/usr/bin/env bash
# Debian's Chromium and ChromeDriver for the browser tests (tests/browser.py).
# Idempotent: does nothing when /usr/bin/chromium exists. Quiet on success; apt's output
# is shown, and the script exits non-zero, when the install fails.
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
    exit 0
fi

sudo=""
if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || { echo "install-browser: not root and no sudo: install chromium and chromium-driver by hand" >&2; exit 1; }
    sudo="sudo"
fi

log="$(mktemp)"
trap 'rm -f "$log"' EXIT
export DEBIAN_FRONTEND=noninteractive
if ! { $sudo apt-get update -q && $sudo apt-get install -y -q --no-install-recommends chromium chromium-driver; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "install-browser: apt-get failed to install chromium chromium-driver (output above)" >&2
    exit 1
fi
if [ ! -x /usr/bin/chromium ]; then
    echo "install-browser: apt-get succeeded but /usr/bin/chromium is missing" >&2
    exit 1
fi
echo "install-browser: $(/usr/bin/chromium --version 2>/dev/null || echo chromium) installed"
