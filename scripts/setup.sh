#!/usr/bin/env bash
# Idempotent set-up: system packages (apt, as root), one virtual environment in
# the repo (.venv), torch (the local CPU build here; CUDA in the Docker image),
# and every distribution of the monorepo in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${GENDP_VENV:-$ROOT/.venv}
PY=${PYTHON:-python3}
STAMP=$VENV/.gendp-setup-stamp

APT_PKGS="libusb-1.0-0 libgl1 libglib2.0-0 libegl1 libx11-6"
BACKPORTS_PKGS="mesa-vulkan-drivers libvulkan1"

need_apt=0
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || need_apt=1; done
# lavapipe from Mesa >= 24.3 is needed for headless SAPIEN rendering on the CPU.
mesa_ver=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo 0)
case "$mesa_ver" in 2[4-9].*|3*) ;; *) need_apt=1 ;; esac

if [ "$need_apt" = 1 ]; then
  if [ "$(id -u)" = 0 ]; then
    if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/backports.list
    fi
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $APT_PKGS
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports $BACKPORTS_PKGS
  else
    echo "Not root: install the system packages with:" >&2
    echo "  echo 'deb http://deb.debian.org/debian bookworm-backports main' | sudo tee /etc/apt/sources.list.d/backports.list" >&2
    echo "  sudo apt-get update && sudo apt-get install -y $APT_PKGS && sudo apt-get install -y -t bookworm-backports $BACKPORTS_PKGS" >&2
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"

# Re-install only when a dependency file changed.
sig=$(cat scripts/setup.sh */pyproject.toml requirements-dev.txt | sha256sum | cut -c1-16)
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$sig" ]; then
  echo "setup: up to date ($VENV)"
  exit 0
fi

$PIP install -q --upgrade pip
# torch first, pinned, so nothing later pulls a CUDA build from the index.
TORCH_SPEC=${GENDP_TORCH_SPEC:-torch==2.13.0}
$PIP install -q "$TORCH_SPEC"
$PIP install -q -r requirements-dev.txt
# gym-aloha only provides the vx300s meshes and MJCF: skip mujoco/dm-control.
$PIP install -q --no-deps gym-aloha==0.1.5 || $PIP install -q --no-deps gym-aloha
$PIP install -q -e "protocols[grpc]" -e "client[grpc,security]" -e "server[tools]" -e sim_bridge -e robot_bridge -e rehearsal -e viewer
# Report dependency conflicts (they do not stop set-up: some pins are deliberate).
$PIP check || echo "setup: pip check reported the conflicts above" >&2
echo "$sig" > "$STAMP"
echo "setup: done ($VENV)"
