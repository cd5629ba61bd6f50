#!/bin/sh
# Headless Chromium for tests/test_docs_browser.py (/docs rendered offline in a real browser), from Debian's
# packages: `chromium-headless-shell` (about 270 MB installed). Nothing to do where a Chromium is already on PATH;
# where apt-get cannot run (not root, not Debian) it says so and the browser test is skipped with that reason.
set -u
for b in chromium-headless-shell chromium; do
    command -v "$b" >/dev/null 2>&1 && exit 0
done
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install_browser: no Chromium and no root apt-get here; tests/test_docs_browser.py will be skipped" >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -q --no-install-recommends chromium-headless-shell >/dev/null 2>&1 || {
    apt-get update -q >/dev/null 2>&1 && apt-get install -y -q --no-install-recommends chromium-headless-shell >/dev/null
} || echo "install_browser: apt-get could not install chromium-headless-shell" >&2
exit 0
