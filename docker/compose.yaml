# A Dask scheduler, two workers and a recon driver sharing one volume (/data).
#   docker compose -f docker/compose.yaml up --build
# The driver runs the pipeline on /data/photos into /data/work with its parallel stages on the workers.
services:
  scheduler:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: recon
    entrypoint: ["dask", "scheduler"]
    command: ["--port", "8786", "--no-dashboard"]
  worker-1: &worker
    image: recon
    depends_on: [scheduler]
    entrypoint: ["dask", "worker"]
    command: ["tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--no-dashboard"]
    environment: {OMP_NUM_THREADS: "1", OPENBLAS_NUM_THREADS: "1"}
    volumes: [data:/data]
  worker-2: *worker
  driver:
    image: recon
    depends_on: [worker-1, worker-2]
    command: ["run", "/data/photos", "-o", "/data/work", "--executor", "dask", "--scheduler", "tcp://scheduler:8786"]
    volumes: [data:/data]
volumes:
  data: {}
