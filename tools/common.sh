# Shell pieces shared by tools/test and tools/demo (sourced, not run).

TF_NEED_PKGS=(libuv1-dev libcjson-dev libcmocka-dev meson ninja-build pkg-config python3 socat)

# install_missing PKG...: apt-get installs the packages that are not installed (root only).
install_missing() {
    command -v dpkg-query >/dev/null || return 0
    local missing=()
    for p in "$@"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if [ "$(id -u)" -ne 0 ]; then
        echo "missing Debian packages (run as root to install them): ${missing[*]}" >&2
        return 1
    fi
    echo "installing ${missing[*]}"
    if [ -z "${TF_APT_UPDATED:-}" ]; then
        apt-get update -qq >/dev/null 2>&1 || true
        export TF_APT_UPDATED=1
    fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

# ensure_build DIR LOG [meson options...]: configure DIR (or apply the options to an
# existing one), then build it.
ensure_build() {
    local dir=$1 log=$2; shift 2
    if [ ! -f "$dir/build.ninja" ]; then
        meson setup "$dir" "$@" >"$log" 2>&1 || { tail -30 "$log"; return 1; }
    elif [ $# -gt 0 ]; then
        meson configure "$dir" "$@" >"$log" 2>&1 || { tail -30 "$log"; return 1; }
    fi
    ninja -C "$dir" >>"$log" 2>&1 || { grep -E 'error|warning' "$log" | head -40; return 1; }
}
