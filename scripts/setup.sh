#!/usr/bin/env bash
# Idempotent set-up: the Vulkan driver SAPIEN needs, a .venv, and msgbench installed editable.
# A second run with nothing changed only checks and exits (well under 30 s).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3

log() { printf '[setup] %s\n' "$*"; }

mesa_major() {
  dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/' || true
}

install_vulkan() {
  local major
  major=$(mesa_major)
  if [ -n "$major" ] && [ "$major" -ge 25 ] && dpkg-query -W libvulkan1 >/dev/null 2>&1; then
    log "Vulkan: mesa-vulkan-drivers $major.x present"
    return
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    log "Vulkan: no apt-get here; install Mesa >= 25 lavapipe (mesa-vulkan-drivers) yourself"
    return
  fi
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  local debver
  debver=$(cut -d. -f1 /etc/debian_version 2>/dev/null || echo 0)
  if [ "$debver" = "12" ]; then
    # Debian 12's own Mesa (22.x) lacks VK_KHR_external_semaphore_fd; bookworm-backports has 25.x.
    local src=/etc/apt/sources.list.d/msgbench-bookworm-backports.sources
    if [ ! -f "$src" ]; then
      local uris keyring
      uris=$(grep -h -m1 '^URIs:' /etc/apt/sources.list.d/debian.sources 2>/dev/null | awk '{print $2}' || true)
      keyring=$(grep -h -m1 '^Signed-By:' /etc/apt/sources.list.d/debian.sources 2>/dev/null | awk '{print $2}' || true)
      uris=${uris:-http://deb.debian.org/debian}
      keyring=${keyring:-/usr/share/keyrings/debian-archive-keyring.gpg}
      printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: %s\n' \
        "$uris" "$keyring" | $sudo tee "$src" >/dev/null
      log "Vulkan: added $src"
    fi
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq -t bookworm-backports \
      mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  log "Vulkan: installed mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
}

install_browser() {
  # Debian's headless chromium runs the viewer's browser test (tests/test_viz.py).
  if command -v chromium >/dev/null 2>&1; then
    log "browser: chromium present"
    return
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    log "browser: no apt-get here; install chromium yourself, or the viewer's browser test is skipped"
    return
  fi
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends chromium >/dev/null
  log "browser: installed chromium $(dpkg-query -W -f='${Version}' chromium)"
}

install_python() {
  if [ ! -x "$VENV/bin/python" ]; then
    log "creating $VENV"
    "$PY" -m venv "$VENV"
  fi
  # Re-install only when the dependency pins change.
  local stamp="$VENV/.msgbench-deps"
  local want
  want=$(cat pyproject.toml requirements.lock 2>/dev/null | sha256sum | cut -d' ' -f1)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    log "python: .venv up to date"
    return
  fi
  log "python: installing (about 2 minutes on a fresh machine)"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # torch first and exactly: the CPU wheel on disk. A looser spec downloads a CUDA build.
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -c requirements.lock -e ".[test]"
  echo "$want" > "$stamp"
  log "python: done"
}

install_vulkan
install_browser
install_python
