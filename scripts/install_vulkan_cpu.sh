#!/usr/bin/env bash
# Install a CPU Vulkan driver (Mesa 25 "lavapipe") privately, for ManiSkill3 / SAPIEN 3 on machines without a GPU.
#
# Why: SAPIEN 3 needs a Vulkan device even for state observations (building actors creates render materials).
# Debian bookworm's own lavapipe (Mesa 22.3) is rejected by SAPIEN ("failed to find a rendering device"); the one in
# Mesa 25.0.7 from bookworm-backports works. Installing that system-wide would upgrade the whole system Mesa (OpenGL
# included), so this script only *extracts* the backports packages into a private folder and writes an ICD file
# pointing at the extracted driver. Nothing outside that folder changes except the apt packages named below.
#
# What it does (idempotent: re-running it skips the steps already done):
#   1. apt-get install libvulkan1 (the Vulkan loader) and mesa-vulkan-drivers (bookworm's; only to pull the
#      runtime libraries that lavapipe links against: xcb, wayland, zstd, libllvm15, ...).
#   2. with a private apt state (it does not touch the system's sources or lists), download from bookworm-backports
#      mesa-vulkan-drivers=$MESA_VERSION plus libdrm2 / libdrm-amdgpu1 (lavapipe 25 needs libdrm >= 2.4.121,
#      bookworm has 2.4.114) and extract them with dpkg -x.
#   3. write $DIR/lvp_icd_local.json with the absolute path of the extracted libvulkan_lvp.so.
#   4. print the two export lines. tdmpc2's ManiSkill adapter also sets them itself when $DIR exists and
#      VK_ICD_FILENAMES is unset.
#
# Usage: sudo scripts/install_vulkan_cpu.sh [DIR]     then: eval "$(scripts/install_vulkan_cpu.sh [DIR])"
#        (only the export lines go to stdout; progress goes to stderr)
# Usage: sudo scripts/install_vulkan_cpu.sh [DIR]     (default DIR: $HOME/.cache/tdmpc2-vulkan, or $TDMPC2_VULKAN_DIR)
# Needs: Debian 12 (bookworm) or a derivative with the same packages, root (or sudo) for step 1, network access.
set -euo pipefail

DIR="${1:-${TDMPC2_VULKAN_DIR:-$HOME/.cache/tdmpc2-vulkan}}"
MESA_VERSION="${MESA_VERSION:-25.0.7-2~bpo12+1}"
# Multiarch triplet of the system libraries (x86_64-linux-gnu, aarch64-linux-gnu, ...).
ARCH_TRIPLET="$(dirname "$(find /usr/lib /lib -maxdepth 2 -name 'libc.so.6' -path '*-linux-gnu*' 2>/dev/null \
    | head -n1)" 2>/dev/null | xargs basename 2>/dev/null || true)"
case "$ARCH_TRIPLET" in *-linux-gnu*) ;; *) ARCH_TRIPLET=x86_64-linux-gnu ;; esac
LIBDIR="$DIR/root/usr/lib/$ARCH_TRIPLET"
ICD="$DIR/lvp_icd_local.json"

log() { printf '[install_vulkan_cpu] %s\n' "$*" >&2; }
die() { log "ERROR: $*"; exit 1; }

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || die "run as root or install sudo (step 1 needs apt-get install)"
    SUDO="sudo"
fi
command -v apt-get >/dev/null || die "apt-get not found: this script supports Debian 12 (bookworm) only"

# The Debian mirror the system already uses (one-line .list files or deb822 .sources files).
mirror() {
    local m=""
    m="$(grep -hsE '^\s*deb\s' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
        | grep -v security | grep -oE 'https?://[^ ]+/debian/?' | head -n1 || true)"
    if [ -z "$m" ]; then
        m="$(grep -hsE '^\s*URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null \
            | grep -v security | grep -oE 'https?://[^ ]+/debian/?' | head -n1 || true)"
    fi
    echo "${m:-http://deb.debian.org/debian}"
}

# --- 1. loader and runtime libraries ---------------------------------------------------------------------------
need=()
for pkg in libvulkan1 mesa-vulkan-drivers; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ "${#need[@]}" -gt 0 ]; then
    log "apt-get install ${need[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
else
    log "libvulkan1 and mesa-vulkan-drivers already installed"
fi

# --- 2. private Mesa 25 lavapipe + backports libdrm -------------------------------------------------------------
if [ -f "$LIBDIR/libvulkan_lvp.so" ] && [ -f "$LIBDIR/libdrm.so.2" ]; then
    log "lavapipe already extracted in $DIR"
else
    MIRROR="$(mirror)"
    log "downloading mesa-vulkan-drivers=$MESA_VERSION and libdrm from $MIRROR bookworm-backports"
    mkdir -p "$DIR/lists/partial" "$DIR/cache/archives/partial" "$DIR/debs" "$DIR/root"
    signed=""
    [ -f /usr/share/keyrings/debian-archive-keyring.gpg ] && signed="[signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] "
    echo "deb ${signed}$MIRROR bookworm-backports main" > "$DIR/backports.list"
    A=(-o "Dir::Etc::sourcelist=$DIR/backports.list" -o "Dir::Etc::sourceparts=/nonexistent"
       -o "Dir::State::Lists=$DIR/lists" -o "Dir::Cache=$DIR/cache" -o "APT::Get::List-Cleanup=0"
       -o "APT::Sandbox::User=root")  # the _apt user cannot write a private folder under $HOME
    apt-get "${A[@]}" update -qq || die "apt-get update of bookworm-backports failed (no network?)"
    avail="$(apt-cache "${A[@]}" madison mesa-vulkan-drivers | awk -F'|' '{gsub(/ /,"",$2); print $2}')"
    version="$MESA_VERSION"
    if ! grep -qxF "$MESA_VERSION" <<<"$avail"; then
        version="$(head -n1 <<<"$avail")"
        [ -n "$version" ] || die "bookworm-backports has no mesa-vulkan-drivers"
        log "WARNING: $MESA_VERSION is not on the mirror any more; using $version"
    fi
    (
        cd "$DIR/debs"
        rm -f ./*.deb
        apt-get "${A[@]}" download \
            "mesa-vulkan-drivers=$version" libdrm2/bookworm-backports libdrm-amdgpu1/bookworm-backports >&2
        for f in ./*.deb; do dpkg -x "$f" "$DIR/root"; done
    )
    [ -f "$LIBDIR/libvulkan_lvp.so" ] || die "libvulkan_lvp.so not found after extraction (expected in $LIBDIR)"
fi

# --- 3. ICD file pointing at the private driver ------------------------------------------------------------------
src_icd="$(ls "$DIR"/root/usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -n1 || true)"
api="1.3"
if [ -n "$src_icd" ]; then
    api="$(grep -oE '"api_version"\s*:\s*"[^"]+"' "$src_icd" | grep -oE '[0-9]+\.[0-9]+(\.[0-9]+)?' | head -n1 || echo 1.3)"
fi
cat > "$ICD" <<JSON
{
    "ICD": {
        "api_version": "$api",
        "library_path": "$LIBDIR/libvulkan_lvp.so"
    },
    "file_format_version": "1.0.0"
}
JSON

# Libraries the driver cannot find even with the private folder on the path would make SAPIEN fail later with an
# obscure message; say so now.
missing="$(LD_LIBRARY_PATH="$LIBDIR" ldd "$LIBDIR/libvulkan_lvp.so" | awk '/not found/ {print $1}' || true)"
[ -z "$missing" ] || die "libvulkan_lvp.so needs libraries that are not installed: $missing"

log "done: lavapipe in $LIBDIR"
echo "export VK_ICD_FILENAMES=$ICD"
echo "export LD_LIBRARY_PATH=$LIBDIR\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
