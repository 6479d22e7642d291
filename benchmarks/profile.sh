#!/usr/bin/env bash
# Instruction-count profile of one criterion benchmark of crates/farnav-core/benches/stages.rs.
#
#   benchmarks/profile.sh [FILTER] [SECONDS]
#   benchmarks/profile.sh detect/752x580/auto_local 3
#
# Builds the bench binary (release profile with debug info), runs the benchmarks matching FILTER
# for SECONDS of profiling time under callgrind (counting only the timed iterations, not the
# scene set-up), and prints the functions with the most
# instructions. The callgrind.out file is kept in target/profile/ for kcachegrind.
set -euo pipefail
filter="${1:-process_frame/752x580/robust}"
seconds="${2:-3}"
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bin="$(cargo bench -p farnav-core --bench stages --no-run --message-format=json 2>/dev/null \
  | python3 -c 'import json,sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "stages" and m.get("executable"):
        print(m["executable"])' | tail -n 1)"
if [ -z "$bin" ]; then
  echo "profile.sh: could not build the stages bench" >&2
  exit 1
fi
out="$root/target/profile"
mkdir -p "$out"
tag="$(echo "$filter" | tr '/ ' '__')"
valgrind --tool=callgrind --callgrind-out-file="$out/callgrind.$tag.out" \
  --collect-atstart=no --toggle-collect="*Bencher*iter*" \
  "$bin" --bench --profile-time "$seconds" "$filter" >/dev/null
callgrind_annotate --inclusive=no "$out/callgrind.$tag.out" 2>/dev/null | head -n 40
echo "full profile: $out/callgrind.$tag.out"
