# Default parameters of force_monitor (load with --ros-args --params-file <this file>).
# In simulation run it with -p use_sim_time:=true, as every node of the cell.
force_monitor:
  ros__parameters:
    buffer_seconds: 1.0          # [s of sample time] FIFO length; the paper's one second
    ratio: 0.2                   # [1] |mean - static| / |static| that is a contact; the paper's 20 %
    compare: fifo_mean           # fifo_mean (the paper); beyond it: sample (each raw sample) or
                                 # cusum (Page's CUSUM per axis and sign, force_logic)
    silence_timeout: 0.1         # [s of sample time] 12 missed samples at 125 Hz: silent sensor
    wall_silence_timeout: 3.0    # [s wall] no sample this long: dead bridge (its /clock stops too);
                                 # above the bridge's 2 s lockstep_timeout (another monitor's hold)
    min_static_norm: 5.0         # [N] smallest |static| arming accepts (20 % of it >= 1 N)
    cusum_drift: 0.5             # [noise std] cusum: allowance a sample (half the step found fastest)
    cusum_limit: 18.0            # [noise std] cusum: decision limit (about 155 h armed per false alarm)
    cusum_sigma_floor: 3.6       # [N] cusum: least per-axis noise the sums scale by (CB3: 3.6 N)
    cusum_sigma_max: 10.0        # [N] cusum: arming refused above this noise at rest (CB3 precision)
    stop_timeout: 1.0            # [s wall] longest wait for /ur5/stop to answer
