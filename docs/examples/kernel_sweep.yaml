# The kernel comparison of docs/graph.md ("Kernels"): Huber against Cauchy (the default) on
# the embedded simulated drives. `./run.sh fgnss sweep docs/examples/kernel_sweep.yaml --out
# out/kernels`. The real recordings ran the same grid with `methods: [fgo, isam2]` (no
# LiDAR): add them as drives with `obs`, `nav`, `truth` (docs/sweep.md).
drives:
  - name: hk
    dataset: hk_drive_dynamic
  - name: busstop
    dataset: busstop_static
  - name: canyon
    dataset: canyon_drive
    set: ["gating.detector=bus+map"]
methods: [fgo, fgo-ne, isam2-ne]
set: ["output.report=false"]
grid:
  graph.robust_kernel: [huber, cauchy]
