#!/usr/bin/env bash
# Installs Curiosity into ./.venv with everything it needs, on a fresh Debian/Ubuntu machine.
#   scripts/install.sh           the project and its runtime dependencies
#   scripts/install.sh --ray     plus Ray, for curiosity train/evaluate/sweep --ray
#   scripts/install.sh --test    plus Ray, the test tools and the system packages the tests use
set -euo pipefail
cd "$(dirname "$0")/.."
extras=""
if [[ "${1:-}" == "--ray" ]]; then
  extras="[ray]"
elif [[ "${1:-}" == "--test" ]]; then
  extras="[test,ray]"
  # The integration tests start a real MQTT broker, and drive the operator console in Debian's
  # chromium (Playwright uses it as is: no browser download).
  missing=()
  command -v mosquitto >/dev/null 2>&1 || missing+=(mosquitto)
  [[ -x /usr/bin/chromium ]] || missing+=(chromium)
  # The PX4 SITL tests unpack ../shared/px4's .tar.zst.
  command -v zstd >/dev/null 2>&1 || missing+=(zstd)
  # The Ray tests find actor processes by name.
  command -v pgrep >/dev/null 2>&1 || missing+=(procps)
  if [[ ${#missing[@]} -gt 0 ]]; then
    sudo=""
    [[ $(id -u) -eq 0 ]] || sudo="sudo"
    $sudo apt-get update -q && $sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
  fi
fi
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".${extras}"
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
echo "installed into $(pwd)/.venv"
