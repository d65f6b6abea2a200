#!/usr/bin/env bash
# Install the Debian packages the test suite and the demo need when missing, and nothing else.
#
#   postgresql  a real PostgreSQL server the site's store tests start themselves (initdb, pg_ctl)
#   chromium    headless Chromium that Playwright drives for the site's browser tests
#   libosmesa6  offscreen OpenGL (OSMesa) MuJoCo renders rollout videos with (MUJOCO_GL=osmesa)
#   procps      `ps`, which the Ray cluster tests use to check that no Ray process is left
#
# Run by `make test` (and so by .ci/run) before pytest, and by `make demo` (its rollout video).
# Needs root (or sudo) only when a package is missing; each check is a file test, so an up-to-date machine pays nothing.
set -euo pipefail

missing=()
ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || missing+=(postgresql)
[ -x /usr/bin/chromium ] || missing+=(chromium)
fc-list 2>/dev/null | grep -qi dejavu || missing+=(fonts-dejavu-core)
ls /usr/lib/*/libOSMesa.so.* >/dev/null 2>&1 || missing+=(libosmesa6)
command -v ps >/dev/null 2>&1 || missing+=(procps)

if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
echo "system_packages.sh: installing ${missing[*]} (Debian packages)" >&2
if [ "$(id -u)" -eq 0 ]; then
  sudo=()
elif command -v sudo >/dev/null 2>&1; then
  sudo=(sudo)
else
  echo "system_packages.sh: ${missing[*]} missing and not root; run: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get update -qq
"${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
