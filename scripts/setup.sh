#!/usr/bin/env bash
# Set up Ajar on a fresh Debian 12/13 machine: system packages (as root, through apt), then the Python virtual
# environment .venv/ in the repo root with the project installed editable with its dev, docs, objects and ray extras.
# Idempotent: a second run checks and returns in a few seconds. Fails with a message naming the step.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { echo "[setup] $*" >&2; }
fail() { echo "[setup] FAILED: $*" >&2; exit 1; }

# ---------------------------------------------------------------------------------------------- system packages
# SAPIEN renders on the CPU through Mesa's lavapipe Vulkan driver, which must be >= 24.3 (Debian 12 ships 22.3:
# take mesa-vulkan-drivers from bookworm-backports). opencv-python (pulled in by sapien) needs libGL and glib.
# chromium: the browser tests drive Debian's Chromium through Playwright (`playwright install` cannot download here).
APT_PACKAGES=(mesa-vulkan-drivers libvulkan1 libgl1 libglib2.0-0 chromium)
MIN_MESA=24.3

mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed 's/^[0-9]*://' || true; }
version_ge() { [ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -n1)" = "$2" ]; }

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
mesa="$(mesa_version)"
if [ ${#missing[@]} -gt 0 ] || ! version_ge "${mesa:-0}" "$MIN_MESA"; then
  [ "$(id -u)" = 0 ] || fail "system packages missing (${missing[*]:-mesa-vulkan-drivers >= $MIN_MESA}); run this script as root"
  command -v apt-get >/dev/null || fail "apt-get not found: this script supports Debian 12 and 13"
  . /etc/os-release
  target=()
  if [ "${VERSION_CODENAME:-}" = bookworm ]; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      step "adding bookworm-backports (Mesa >= $MIN_MESA for SAPIEN's CPU renderer)"
      printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        > /etc/apt/sources.list.d/bookworm-backports.sources
    fi
    target=(-t bookworm-backports)
  fi
  step "apt-get install ${APT_PACKAGES[*]}"
  apt-get update -q >/dev/null || fail "apt-get update (is the Debian mirror reachable?)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${target[@]}" "${APT_PACKAGES[@]}" >/dev/null \
    || fail "apt-get install ${APT_PACKAGES[*]}"
  mesa="$(mesa_version)"
  version_ge "$mesa" "$MIN_MESA" || fail "mesa-vulkan-drivers is $mesa, SAPIEN needs >= $MIN_MESA"
fi

# ---------------------------------------------------------------------------------------------- python
PYTHON="${PYTHON:-python3}"
"$PYTHON" -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null \
  || fail "$PYTHON is not Python >= 3.11 (set PYTHON=/path/to/python3.11)"
if [ ! -x .venv/bin/python ]; then
  step "creating .venv"
  "$PYTHON" -m venv .venv || fail "python -m venv .venv (install python3-venv)"
fi
stamp=.venv/.ajar-installed
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  step "installing Python dependencies into .venv (torch==2.13.0 CPU build; first run takes a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null || fail "pip upgrade"
  .venv/bin/python -m pip install -q -e ".[dev,docs,objects,ray]" || fail "pip install -e .[dev,docs,objects,ray]"
  echo "$want" > "$stamp"
fi
.venv/bin/python -c "import gtsam, numpy, pipeline, sim, app" || fail "the installed project does not import"
step "ready: .venv"
