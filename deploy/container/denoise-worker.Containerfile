# The stand-alone denoise worker for a GPU host (docs/deploy.md):
#
#   podman build -f deploy/container/denoise-worker.Containerfile -t capture-denoise .
#   podman run --rm --network host --device nvidia.com/gpu=all \
#       -v ./deploy/zenoh:/etc/capture-service/zenoh:ro capture-denoise \
#       --zenoh-config /etc/capture-service/zenoh/denoise-host.json5 --engine onnxruntime --providers cuda,cpu
#
# It connects out to the lab's router (no port is published); the shipped model is in the
# image. For CUDA, install onnxruntime-gpu in place of onnxruntime (ONNXRUNTIME below).
FROM docker.io/library/python:3.12-slim

ARG ONNXRUNTIME=onnxruntime
RUN useradd --system --create-home --home-dir /var/lib/capture capture
COPY . /src
RUN pip install --no-cache-dir /src \
    && if [ "$ONNXRUNTIME" != onnxruntime ]; then \
         pip uninstall -y onnxruntime && pip install --no-cache-dir "$ONNXRUNTIME"; fi \
    && rm -rf /src

USER capture
WORKDIR /var/lib/capture
ENV PYTHONUNBUFFERED=1
ENTRYPOINT ["capture-service", "denoise"]
CMD ["--zenoh-config", "/etc/capture-service/zenoh/denoise-host.json5"]
