#!/usr/bin/env bash
# Build the headless headset (the package's protocol layer on a libzmq transport) with mono's mcs:
#   build.sh OUT_DIR   ->  OUT_DIR/HeadlessHeadset.exe (+ Comanip.Headset.Protocol.dll, Newtonsoft.Json.dll)
# tests/test_unity_headless.py builds and runs it; it needs libzmq.so.5 (Debian: libzmq5) only to run.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PKG="$(cd "$HERE/../.." && pwd)"
OUT="${1:?usage: build.sh OUT_DIR}"
first_existing() {
  for f in "$@"; do
    if [ -f "$f" ]; then echo "$f"; return 0; fi
  done
  return 1
}
NEWTONSOFT="${NEWTONSOFT_DLL:-$(first_existing /usr/lib/cli/Newtonsoft.Json-5.0/Newtonsoft.Json.dll /usr/lib/mono/gac/Newtonsoft.Json/*/Newtonsoft.Json.dll || true)}"
[ -n "$NEWTONSOFT" ] || { echo "build.sh: Newtonsoft.Json.dll not found: apt-get install libnewtonsoft-json-cil-dev" >&2; exit 1; }
mkdir -p "$OUT"
cp "$NEWTONSOFT" "$OUT/"
mapfile -t PROTOCOL_SRC < <(find "$PKG/Runtime/Protocol" -name '*.cs' | sort)
mapfile -t HEADLESS_SRC < <(find "$HERE" -name '*.cs' | sort)
mcs -langversion:7 -target:library -warnaserror+ -nowarn:1591 -out:"$OUT/Comanip.Headset.Protocol.dll" \
    -r:"$OUT/Newtonsoft.Json.dll" -r:System.Core.dll "${PROTOCOL_SRC[@]}"
mcs -langversion:7 -target:exe -warnaserror+ -out:"$OUT/HeadlessHeadset.exe" \
    -r:"$OUT/Comanip.Headset.Protocol.dll" -r:"$OUT/Newtonsoft.Json.dll" -r:System.Core.dll "${HEADLESS_SRC[@]}"
echo "built $OUT/HeadlessHeadset.exe"
