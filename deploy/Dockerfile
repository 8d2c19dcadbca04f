# aec_dist on CPU: the image the cluster-launcher and KubeRay manifests run.
#   docker build -f deploy/Dockerfile -t aec-dist:0.1.0 .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# The CPU build of torch (the default index serves a multi-GB CUDA build).
RUN pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/aec_dist
COPY pyproject.toml README.md ./
COPY aec_dist ./aec_dist
COPY protos ./protos
RUN pip install .

# Ray GCS, dashboard (jobs API, metrics), client; aec_dist gRPC status.
EXPOSE 6379 8265 10001 50051
# Run as an unprivileged user: pybullet, torch and Ray need no root.
RUN useradd --create-home ray
USER ray
WORKDIR /home/ray
CMD ["python", "-m", "aec_dist.launch", "--help"]
