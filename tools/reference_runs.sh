#!/usr/bin/env bash
# The runs a behaviour-preserving refactor must leave unchanged, into OUT (compare two with
# tools/compare_runs.py): fgnss demo; tst2019 with ls,wls-ef,fgo,isam2,fixed-lag; the
# simulated LiDAR drives with bus+map and odometry, panorama, the kumar preset; a live
# replay with the bag. Logs go to OUT.logs/. tst2019 from $FGNSS_DATA or ../shared/data.
set -euo pipefail
OUT=${1:?usage: tools/reference_runs.sh OUT}
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout, whatever .venv points at
F="./run.sh fgnss"
D=${FGNSS_DATA:-../shared/data}/tst2019
rm -rf "$OUT" "$OUT.logs"
mkdir -p "$OUT" "$OUT.logs"
$F demo --out "$OUT/demo" > "$OUT.logs/demo.log" 2>&1  # also generates the embedded drives
$F solve --obs $D/COM3_190428_124409.obs --nav $D/hksc1180.19n --nav $D/hksc1180.19b \
  --truth $D/groundTruth_TST.csv --methods ls,wls-ef,fgo,isam2,fixed-lag --out "$OUT/tst" \
  > "$OUT.logs/tst.log" 2>&1
drive() { ls -d datasets/cache/"$1"-*/ | head -1; }
solve() {  # name drive methods sets...
  local name=$1 s; s=$(drive "$2"); shift 2
  $F solve --obs "$s/rover.obs" --nav "$s/rover.nav" --bag "$s/drive.bag" \
    --truth "$s/truth.csv" --out "$OUT/$name" --methods "$@" > "$OUT.logs/$name.log" 2>&1
}
solve canyon-busmap canyon_drive wls-ef,wls-ef-ne,fgo-ne,isam2-ne --set graph.lidar_odometry=true
solve busstop-busmap busstop_static wls-ef,wls-ef-ne,fgo-ne,isam2-ne \
  --set graph.lidar_odometry=true
solve busstop-pano busstop_static wls-ef-ne,fgo-ne --set gating.detector=panorama
solve busstop-kumar busstop_static wls-ef-ne --config kumar
S=$(drive busstop_static)
$F live --pace 0 --quiet --obs "$S/rover.obs" --nav "$S/rover.nav" --bag "$S/drive.bag" \
  --out "$OUT/busstop-live" > "$OUT.logs/live.log" 2>&1
echo "reference runs in $OUT"
