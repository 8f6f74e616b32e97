#!/usr/bin/env bash
# Make assets/fonts/DejaVuSans-ascii.ttf, the font `storm report` labels its PNG with: DejaVu
# Sans (Debian's fonts-dejavu-core) cut to printable ASCII plus the few symbols the picture
# uses, so the binary carries about 10 KB instead of 750 KB. The licence (assets/fonts/LICENSE-DejaVu.txt)
# allows modified copies under a name without "Bitstream" or "Vera"; DejaVu has neither.
#
#   bash scripts/plot-font.sh   # needs fonts-dejavu-core and Python 3 (installs fonttools in .venv-font)
set -euo pipefail
cd "$(dirname "$0")/.."
src=/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
[ -f "$src" ] || { echo "plot-font: $src missing (apt-get install fonts-dejavu-core)" >&2; exit 1; }
FONTTOOLS_VENV=${FONTTOOLS_VENV:-.venv-font}
[ -x "$FONTTOOLS_VENV/bin/pyftsubset" ] || { python3 -m venv "$FONTTOOLS_VENV" && "$FONTTOOLS_VENV/bin/pip" install -q fonttools==4.55.3; }
"$FONTTOOLS_VENV/bin/pyftsubset" "$src" --unicodes="U+0020-007E,U+00B1,U+2013,U+2191" \
    --layout-features='' --no-hinting --desubroutinize --output-file=assets/fonts/DejaVuSans-ascii.ttf
cp /usr/share/doc/fonts-dejavu-core/copyright assets/fonts/LICENSE-DejaVu.txt
echo "plot-font: wrote assets/fonts/DejaVuSans-ascii.ttf ($(stat -c %s assets/fonts/DejaVuSans-ascii.ttf) bytes)"
