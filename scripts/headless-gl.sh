# Sourced by setup-python.sh and setup-libero.sh (which define `log` first): the Debian libraries
# for headless rendering, EGL for MuJoCo's default offscreen path and OSMesa as the fallback.
# Installed only as root; a normal user is told what is missing instead.
need_debs=()
for pkg in libegl1 libgl1 libgles2 libosmesa6; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_debs+=("$pkg")
done
if ((${#need_debs[@]})); then
  if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
    log "installing ${need_debs[*]} (apt)"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_debs[@]}" >/dev/null
  else
    log "warning: missing Debian packages ${need_debs[*]}; headless rendering may fail (run as root to install)"
  fi
fi
