#!/usr/bin/env bash
# `bench report`'s test opens the page in a real headless Chromium; install Debian's package if we may.
# Not fatal: without it that test is skipped with its reason.
for b in chromium chromium-browser google-chrome; do
  command -v "$b" >/dev/null && { echo "chromium: $b present"; exit 0; }
done
if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  echo "chromium: installing Debian's chromium (headless browser for the report test)"
  DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null 2>&1
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 \
    || echo "chromium: install failed; the report's browser test will skip"
else
  echo "chromium: missing and apt-get unavailable; the report's browser test will skip"
fi
exit 0
