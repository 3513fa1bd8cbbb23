#!/usr/bin/env bash
# Vulkan for SAPIEN / ManiSkill3 on a headless CPU machine: Mesa's lavapipe, version 25 or newer.
#
# Why: SAPIEN needs a Vulkan device even for state observations. Debian 12 ships Mesa 22.3, whose lavapipe SAPIEN
# rejects ("failed to find a rendering device"); Mesa 25's works. On Debian 12 the driver therefore comes from the
# bookworm-backports suite, which is enabled by adding it to the machine's existing Debian apt source entry (the
# mirror already configured there is reused). Only `mesa-vulkan-drivers` (and the libdrm it needs) is taken from
# backports: the OpenGL/EGL stack MuJoCo renders with stays the distribution's.
#
# Does nothing when a Mesa >= 25 Vulkan driver is installed. Needs root and apt-get; otherwise says what to do.
# Never fails the install: a machine without it can still run everything except ManiSkill.
set -uo pipefail
MIN_MESA=25

installed_major() {  # major version of the installed mesa-vulkan-drivers, empty when not installed
  local status version
  status=$(dpkg-query -W -f='${db:Status-Status}' mesa-vulkan-drivers 2>/dev/null || true)
  [ "$status" = installed ] || return 0
  version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)
  version=${version#*:}
  echo "${version%%.*}"
}

have=$(installed_major)
if [ -n "$have" ] && [ "$have" -ge "$MIN_MESA" ]; then
  echo "[install] Vulkan: Mesa $have lavapipe already installed"
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" != 0 ]; then
  echo "[install] not root or no apt-get: ManiSkill needs a Vulkan driver (Mesa >= $MIN_MESA lavapipe, package" \
       "mesa-vulkan-drivers; on Debian 12 from bookworm-backports) or a GPU's Vulkan driver"
  exit 0
fi

codename=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")
target=mesa-vulkan-drivers
if [ "$codename" = bookworm ]; then
  suite=bookworm-backports
  if ! grep -rqsw -- "$suite" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    # Add the suite to the existing entry that serves "bookworm" (deb822 .sources or a legacy sources.list line).
    python3 - "$codename" "$suite" <<'PY' || { echo "[install] Vulkan: could not enable $suite; skipped"; exit 0; }
import pathlib, re, sys

codename, suite = sys.argv[1:3]
for path in sorted(pathlib.Path("/etc/apt/sources.list.d").glob("*.sources")):
    stanzas = path.read_text().split("\n\n")
    for i, stanza in enumerate(stanzas):
        suites = re.search(r"^Suites:(.*)$", stanza, re.M)
        enabled = not re.search(r"^Enabled:\s*no\b", stanza, re.M | re.I)
        if suites and enabled and codename in suites.group(1).split() and "/debian" in stanza:
            stanzas[i] = stanza[: suites.end()] + " " + suite + stanza[suites.end():]
            path.write_text("\n\n".join(stanzas))
            print(f"[install] Vulkan: added {suite} to the Suites of {path}")
            sys.exit(0)
legacy = pathlib.Path("/etc/apt/sources.list")
lines = legacy.read_text().splitlines() if legacy.exists() else []
for i, line in enumerate(lines):
    words = line.split()
    rest = words[1:]
    if rest and rest[0].startswith("["):  # deb [options] URI suite components
        while rest and not rest[0].endswith("]"):
            rest = rest[1:]
        rest = rest[1:]
    if words and words[0] == "deb" and len(rest) >= 3 and rest[1] == codename:
        lines.insert(i + 1, line.replace(f" {codename} ", f" {suite} ", 1))
        legacy.write_text("\n".join(lines) + "\n")
        print(f"[install] Vulkan: added a {suite} line after the {codename} line of {legacy}")
        sys.exit(0)
sys.exit(f"[install] Vulkan: no apt source entry serves {codename!r}")
PY
  fi
  target="mesa-vulkan-drivers/$suite"
fi

echo "[install] apt-get install $target (Mesa ${have:-none} -> a Vulkan-capable lavapipe)"
apt-get update -qq || true
if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$target"; then
  echo "[install] Vulkan: apt-get install $target failed; ManiSkill tasks will not start (see docs/maniskill.md)"
  exit 0
fi
have=$(installed_major)
if [ -z "$have" ] || [ "$have" -lt "$MIN_MESA" ]; then
  echo "[install] Vulkan: installed Mesa ${have:-none} lavapipe; SAPIEN may reject it (needs >= $MIN_MESA)"
fi
