#!/usr/bin/env bash
# Runs every fuzz target (or those named) for SECONDS each, one after another, on one core:
#   fuzz/run.sh [SECONDS] [TARGET ...]        (default 600 s, every target)
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`). Corpora start from
# the built-in seeds (`dstcalib_runtime::fuzz::seeds`, written by `dstcalib fuzz-seeds`) and the
# real files under ../shared/data; they grow in fuzz/corpus/<target>/ (not committed). A crash
# leaves its input in fuzz/artifacts/<target>/: copy it to fuzz/regressions/<target>/ under a
# name that says what broke, fix the bug, and tests/fuzz_regressions.rs replays it forever.
# The summary (executions, seconds, corpus size, crashes per target) goes to fuzz/last-run.txt.
set -euo pipefail
cd "$(dirname "$0")"
SECONDS_PER_TARGET="${1:-600}"
shift || true
ALL=(kitti_calib kitti_bin pcd lzf nuscenes_json rig_toml deploy_toml model_card ipc_headers init_file)
TARGETS=("${@:-${ALL[@]}}")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=("${ALL[@]}")
DATA="${DSTCALIB_DATA:-$(cd ../.. && pwd)/shared/data}"

echo "== building the fuzz targets (nightly, no sanitizer: the code under test is safe Rust; debug assertions on)"
cargo +nightly fuzz build -s none
echo "== seeding corpora"
(cd .. && cargo build -q && ./target/debug/dstcalib fuzz-seeds --out fuzz/corpus)
seed() { # target, files...
  local t="$1"; shift
  mkdir -p "corpus/$t"
  for f in "$@"; do [ -f "$f" ] && head -c 65536 "$f" > "corpus/$t/real-$(echo "$f" | md5sum | cut -c1-12)"; done
  return 0
}
if [ -d "$DATA" ]; then
  seed kitti_calib "$DATA"/kitti_object/calib/*.txt "$DATA"/kitti_raw_2011_09_26/*.txt "$DATA"/kitti_raw_2011_09_26/calib/*.txt
  seed kitti_bin $(ls "$DATA"/kitti_object/velodyne/*.bin 2>/dev/null | head -2)
  seed pcd $(find "$DATA"/opencalib -name '*.pcd' 2>/dev/null | head -4)
  seed nuscenes_json "$DATA"/nuscenes_sample/calib.json
else
  echo "   (no real data at $DATA: built-in seeds only)"
fi

: > last-run.txt
printf '%-14s %12s %8s %8s %8s\n' target executions seconds corpus crashes | tee -a last-run.txt
status=0
for t in "${TARGETS[@]}"; do
  mkdir -p "artifacts/$t"
  log="artifacts/$t/last.log"
  echo "== $t: ${SECONDS_PER_TARGET} s (log: fuzz/$log)"
  set +e
  cargo +nightly fuzz run -s none "$t" "corpus/$t" -- -max_total_time="$SECONDS_PER_TARGET" -rss_limit_mb=2048 \
    -timeout=10 -max_len=65536 -print_final_stats=1 >"$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -Eo 'stat::number_of_executed_units: *[0-9]+' "$log" | grep -Eo '[0-9]+$' || echo 0)
  secs=$(grep -Eo 'Done [0-9]+ runs in [0-9]+ second' "$log" | grep -Eo 'in [0-9]+' | grep -Eo '[0-9]+' || echo "$SECONDS_PER_TARGET")
  corpus=$(ls "corpus/$t" | wc -l)
  crashes=$(ls "artifacts/$t" | grep -Ec '^(crash|leak|timeout|oom)-' || true)
  printf '%-14s %12s %8s %8s %8s\n' "$t" "$execs" "$secs" "$corpus" "$crashes" | tee -a last-run.txt
  if [ "$rc" -ne 0 ] || [ "$crashes" -gt 0 ]; then
    echo "   $t FAILED (exit $rc): see fuzz/$log and fuzz/artifacts/$t/" | tee -a last-run.txt
    status=1
  fi
done
exit $status
