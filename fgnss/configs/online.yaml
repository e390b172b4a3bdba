# Online use (`fgnss live`, or `fgnss solve --methods isam2-ne,fixed-lag-ne`): bounded memory
# and latency. Each epoch's fix is emitted when it is processed.
graph:
  lag_s: 10.0                # fixed-lag window (s): memory and update time stay constant
  relinearize_threshold: 0.5 # iSAM2: relinearise states that moved more (metres of range)
  relinearize_skip: 1        # checked each update, from the newest states down (bounded time)
  online_extra_updates: 0    # extra passes per epoch cost latency for ~no accuracy
  covariance: false          # batch-only marginals off
  motion: dynamic            # no look-ahead: stops are detected causally from Doppler
output:
  methods: [wls-ef, isam2]    # with a LiDAR bag: isam2-ne, fixed-lag-ne
