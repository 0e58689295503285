#!/usr/bin/env bash
# Compile the Unity package's protocol layer and its NUnit tests with mono's mcs against
# Debian's Newtonsoft.Json 6 and NUnit 2.6 (older than Unity's, so only the API both share
# compiles), then run them with nunit-console on the shared vectors in protocols/vectors/.
# Exit status is non-zero on any compile error or failing test; the last line is a summary.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PKG="$(dirname "$HERE")"
REPO="$(cd "$PKG/../.." && pwd)"
BUILD="$HERE/.build"

first_existing() {
  for f in "$@"; do
    if [ -f "$f" ]; then echo "$f"; return 0; fi
  done
  return 1
}

NEWTONSOFT="${NEWTONSOFT_DLL:-$(first_existing /usr/lib/cli/Newtonsoft.Json-5.0/Newtonsoft.Json.dll /usr/lib/mono/gac/Newtonsoft.Json/*/Newtonsoft.Json.dll || true)}"
NUNIT="${NUNIT_FRAMEWORK_DLL:-$(first_existing /usr/lib/cli/nunit.framework-2.6.3/nunit.framework.dll /usr/lib/mono/gac/nunit.framework/*/nunit.framework.dll || true)}"
if [ -z "$NEWTONSOFT" ]; then
  echo "run-mono.sh: Newtonsoft.Json.dll not found: apt-get install libnewtonsoft-json-cil-dev (or set NEWTONSOFT_DLL)" >&2
  exit 1
fi
if [ -z "$NUNIT" ]; then
  echo "run-mono.sh: nunit.framework.dll not found: apt-get install libnunit-cil-dev (or set NUNIT_FRAMEWORK_DLL)" >&2
  exit 1
fi
command -v nunit-console >/dev/null || { echo "run-mono.sh: nunit-console not found: apt-get install nunit-console" >&2; exit 1; }

rm -rf "$BUILD"
mkdir -p "$BUILD"
cp "$NEWTONSOFT" "$NUNIT" "$BUILD/"

mapfile -t PROTOCOL_SRC < <(find "$PKG/Runtime/Protocol" -name '*.cs' | sort)
mapfile -t TEST_SRC < <(find "$PKG/Tests/Editor" -name '*.cs' | sort)

# The protocol layer alone, with no reference but Newtonsoft: proves it needs neither UnityEngine nor NetMQ.
mcs -langversion:7 -target:library -warnaserror+ -nowarn:1591 -out:"$BUILD/Comanip.Headset.Protocol.dll" \
    -r:"$BUILD/Newtonsoft.Json.dll" -r:System.Core.dll "${PROTOCOL_SRC[@]}"
mcs -langversion:7 -target:library -warnaserror+ -out:"$BUILD/Comanip.Headset.Tests.dll" \
    -r:"$BUILD/Comanip.Headset.Protocol.dll" -r:"$BUILD/Newtonsoft.Json.dll" -r:"$BUILD/nunit.framework.dll" -r:System.Core.dll \
    "${TEST_SRC[@]}"

# Client/ needs UnityEngine and NetMQ, which are not on this machine (and are not faked): it is
# checked for syntax only. It is compiled for real only inside a Unity project.
mapfile -t CLIENT_SRC < <(find "$PKG/Runtime/Client" -name '*.cs' | sort)
mcs --parse "${CLIENT_SRC[@]}"
echo "csharp: Runtime/Client parsed (${#CLIENT_SRC[@]} files; syntax only, not compiled: no UnityEngine/NetMQ here)"

# The headless headset (the protocol layer on a libzmq transport; Tests/Headless~, which Unity ignores)
# is compiled here too; its whole session against the real server runs in tests/test_unity_headless.py.
mapfile -t HEADLESS_SRC < <(find "$HERE/Headless~" -name '*.cs' | sort)
mcs -langversion:7 -target:exe -warnaserror+ -out:"$BUILD/HeadlessHeadset.exe" \
    -r:"$BUILD/Comanip.Headset.Protocol.dll" -r:"$BUILD/Newtonsoft.Json.dll" -r:System.Core.dll "${HEADLESS_SRC[@]}"
if compgen -G "/usr/lib/*/libzmq.so.5" >/dev/null || [ -f /usr/lib/libzmq.so.5 ]; then
  echo "csharp: Tests/Headless~ compiled; its session against comanip serve runs in tests/test_unity_headless.py"
else
  echo "csharp: Tests/Headless~ compiled; its session test is SKIPPED: libzmq.so.5 not found (apt-get install libzmq5)"
fi

export COMANIP_VECTORS_DIR="$REPO/protocols/vectors"
status=0
(cd "$BUILD" && nunit-console -nologo -noshadow -xml="$BUILD/TestResult.xml" "$BUILD/Comanip.Headset.Tests.dll") \
    >"$BUILD/nunit.log" 2>&1 || status=$?

summary="$(grep -E '^Tests run:' "$BUILD/nunit.log" | tail -1 || true)"
notrun="$(grep -E '^ *Not run:' "$BUILD/nunit.log" | tail -1 || true)"
if [ -z "$summary" ]; then
  cat "$BUILD/nunit.log"
  echo "csharp: nunit-console produced no summary (exit $status)"
  exit 1
fi
run=$(sed -E 's/.*Tests run: ([0-9]+).*/\1/' <<<"$summary")
errors=$(sed -E 's/.*Errors: ([0-9]+).*/\1/' <<<"$summary")
failures=$(sed -E 's/.*Failures: ([0-9]+).*/\1/' <<<"$summary")
ignored=$(sed -E 's/.*Ignored: ([0-9]+).*/\1/' <<<"$notrun")
failed=$((errors + failures))
if [ "$failed" -ne 0 ] || [ "$status" -ne 0 ] || [ "$run" -eq 0 ] || [ "${ignored:-0}" -ne 0 ]; then
  # show what went wrong: nunit-console prints failures after the summary
  sed -n '/^Tests run:/,$p' "$BUILD/nunit.log"
  [ "$failed" -ne 0 ] || failed=1
  echo "csharp: $((run - errors - failures)) passed, $failed failed, ${ignored:-0} skipped"
  exit 1
fi
echo "csharp: $run passed, 0 failed"
