# Parameters of the estimator (ros2 run ocr_nodes estimator --ros-args --params-file ...)
# default_height, default_mass and method are the defaults of ocr_nodes/core/ioc/defaults.py
/**:   # any node that loads this file, in any namespace (-r __ns:=/lab1)
  ros__parameters:
    bag_root: "."              # only bags under this directory may be read ("" = cwd)
    default_height: 0.0        # m; subject height when a request gives 0 (0 = from the track)
    default_mass: 70.0         # kg; subject mass when a request gives 0
    method: ml                 # ml (best-fitting forward solution), cubic, or kkt (thesis)
    default_topic: ""          # Skeleton3D topic when a request gives none ("" = the only one)
    build_cluster_maps: false  # build (and cache) a cluster map when none applies to a fit
    diagnostics_period: 1.0    # s between /diagnostics messages
    scheduler: ""              # Dask scheduler (tcp://host:8786) whose workers fit ("" = here)
