#!/usr/bin/env bash
# One-command set-up for rl4d on a fresh Debian/Ubuntu machine (CPU):
#   1. Debian packages for headless MuJoCo rendering (EGL + Mesa's llvmpipe), when apt-get is available;
#   2. a Vulkan driver for ManiSkill3 / SAPIEN (scripts/install_vulkan.sh: Mesa >= 25 lavapipe, from
#      bookworm-backports on Debian 12; nothing when one is installed);
#   3. the CPU build of torch first (so nothing later pulls a CUDA build);
#   4. rl4d itself, editable, with its test tools (ManiSkill, numpy<2 included), under a constraint that keeps
#      torch where it is.
set -euo pipefail
cd "$(dirname "$0")/.."

if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  missing=()
  for pkg in libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglu1-mesa ffmpeg; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "[install] apt-get install ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
else
  echo "[install] not root or no apt-get: make sure EGL + Mesa (libegl1 libegl-mesa0 libgl1-mesa-dri) are installed"
fi
bash scripts/install_vulkan.sh

PY=${PYTHON:-python3}
if [ -n "${RL4D_CUDA:-}" ]; then
  # GPU machines: keep the CUDA torch that is already installed, add the fast backends.
  "$PY" -m pip install -q --config-settings editable_mode=compat -e ".[dev,text,gpu]"
else
  "$PY" -m pip install -q "torch==2.13.0"
  "$PY" -m pip install -q -c scripts/constraints.txt --config-settings editable_mode=compat -e ".[dev,text]"
fi
"$PY" - <<'PY'
import numpy, torch, torchrl, tensordict, mujoco, metaworld, gymnasium_robotics, mani_skill, sapien, dm_control  # noqa: F401
print(f"[install] ok: torch {torch.__version__} (cuda={torch.cuda.is_available()}), torchrl {torchrl.__version__}, "
      f"tensordict {tensordict.__version__}, mujoco {mujoco.__version__}, mani-skill {mani_skill.__version__}, "
      f"numpy {numpy.__version__}")
PY
