# Dask configuration of the image (/etc/dask/dask.yaml), read by the scheduler, the workers and the
# driver. Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 in their workers, which also freezes glibc's
# mmap threshold at 128 KiB: every large temporary array of the plane sweep is then mapped and unmapped,
# and it runs twice as slowly. recon's LocalCluster sets the same two values (recon/executor.py).
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: 268435456
      MALLOC_MMAP_THRESHOLD_: 16777216
  worker:
    profile:
      enabled: false
