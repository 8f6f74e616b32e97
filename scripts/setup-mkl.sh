#!/usr/bin/env bash
# Intel MKL for `cargo build --release --features mkl`: brings the PyPI wheels (pinned below) into
# ./.mkl (gitignored) as PREFIX/lib (static MKL archives, libiomp5.so) and PREFIX/include.
# vendor/intel-mkl-src (the crate candle's `mkl` feature links through, patched in Cargo.toml)
# finds this prefix by itself and build.rs puts PREFIX/lib in the binaries' rpath, so nothing
# needs MKLROOT or LD_LIBRARY_PATH. Idempotent: a stamp records the pins; a second run with the
# same pins and files present does nothing. Needs `python3 -m pip` that can reach PyPI (about
# 300 MB of wheels, 1.5 GB unpacked); PYTHON=... picks another interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
log() { echo "setup-mkl: $*" >&2; }

prefix=.mkl
pins=(mkl-static==2026.2.0 mkl-include==2026.2.2 intel-openmp==2026.2.1)
stamp_text="${pins[*]}"
python=${PYTHON:-python3}
needed=(lib/libmkl_intel_lp64.a lib/libmkl_intel_thread.a lib/libmkl_core.a lib/libiomp5.so include/mkl.h)

complete() {
  for f in "${needed[@]}"; do [[ -e "$prefix/$f" ]] || return 1; done
}
if [[ -f "$prefix/.storm-setup" ]] && [[ "$(cat "$prefix/.storm-setup")" == "$stamp_text" ]] && complete; then
  log "up to date: $prefix"
  exit 0
fi

wheels="$prefix/wheels"
mkdir -p "$wheels"
log "downloading ${pins[*]}"
"$python" -m pip download -q --disable-pip-version-check --no-deps -d "$wheels" "${pins[@]}"

# A wheel keeps its files under NAME.data/data/{lib,include}; merge those of all three into one
# prefix (what MKL's own layout looks like). Unpack to a temporary folder, then move into place,
# so an interrupted run never leaves a half-written prefix that looks complete.
tmp=$(mktemp -d "$prefix/unpack.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
for pin in "${pins[@]}"; do
  name=${pin%%==*}
  version=${pin##*==}
  whl=$(ls "$wheels"/"${name//-/_}"-"$version"-*.whl)
  log "unpacking $(basename "$whl")"
  "$python" - "$whl" "$tmp" <<'PY'
import sys, zipfile, os
whl, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(whl) as z:
    for info in z.infolist():
        parts = info.filename.split("/")
        # NAME.data/data/lib/... -> lib/...
        if len(parts) > 3 and parts[0].endswith(".data") and parts[1] == "data" and parts[2] in ("lib", "include"):
            rel = os.path.join(*parts[2:])
            if info.is_dir():
                continue
            dest = os.path.join(out, rel)
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            with z.open(info) as src, open(dest, "wb") as dst:
                while True:
                    chunk = src.read(1 << 20)
                    if not chunk:
                        break
                    dst.write(chunk)
            mode = (info.external_attr >> 16) & 0o777
            if mode:
                os.chmod(dest, mode)
PY
done
for d in lib include; do
  rm -rf "${prefix:?}/$d"
  mv "$tmp/$d" "$prefix/$d"
done
# The shared libraries' versioned names (libiomp5.so is itself the real file in the wheel; keep
# whatever symlinks the linker expects).
complete || { log "error: the wheels lack one of ${needed[*]}"; exit 1; }
echo "$stamp_text" >"$prefix/.storm-setup"
# The unpacked prefix is all the build reads; the wheels (~300 MB) are only disk from here on.
rm -rf "$wheels"
log "done: $(du -sh "$prefix/lib" | cut -f1) in $prefix/lib"
