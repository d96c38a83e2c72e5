#!/usr/bin/env bash
# Debian's Chromium and ChromeDriver for the browser tests (tests/browser.py).
# Idempotent: does nothing when /usr/bin/chromium exists. Quiet on success; apt's output
# is shown, and the script exits non-zero, when the install fails.
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
    exit 0
fi

source "$(dirname "$0")/apt-install.sh"
apt_install install-browser chromium chromium-driver
if [ ! -x /usr/bin/chromium ]; then
    echo "install-browser: apt-get succeeded but /usr/bin/chromium is missing" >&2
    exit 1
fi
echo "install-browser: $(/usr/bin/chromium --version 2>/dev/null || echo chromium) installed"
