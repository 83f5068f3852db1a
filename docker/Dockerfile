# recon, CPU-only image. Build from the repository root:
#   docker build -f docker/Dockerfile -t recon .
# Run:  docker run --rm -v "$PWD/photos:/data/photos:ro" -v "$PWD/work:/data/work" recon run /data/photos -o /data/work

# Stage 1: build the wheel of recon and resolve the locked dependencies into a virtual environment.
FROM python:3.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml constraints.txt README.md ./
COPY recon ./recon
RUN python -m venv /opt/recon \
 && /opt/recon/bin/pip install --no-cache-dir --upgrade pip==24.3.1 \
 && /opt/recon/bin/pip install --no-cache-dir -c constraints.txt ".[dask]"

# Stage 2: the runtime: the virtual environment (the presets are package data), the system libraries open3d and VTK
# load (libusb, Mesa EGL/GL for offscreen rendering), and a non-root user.
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 1000 recon
COPY --from=build /opt/recon /opt/recon
COPY docker/dask.yaml /etc/dask/dask.yaml
ENV PATH=/opt/recon/bin:$PATH \
    VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow \
    PYTHONUNBUFFERED=1
# Compile the Numba kernels (synthetic scenes, tracks, bundle adjustment, plane sweep) into the package's
# caches once, as root while the package is writable: a container starts fresh, and would compile them on
# every run (about 10 s). The whole default pipeline on a small synthetic scene, about 80 s on 2 cores.
RUN recon synth /tmp/warm --scene object --views 12 --size 640x480 \
 && recon run /tmp/warm/images -o /tmp/warm/workspace --quiet \
 && rm -rf /tmp/warm
USER recon
WORKDIR /data
ENTRYPOINT ["recon"]
CMD ["--help"]
