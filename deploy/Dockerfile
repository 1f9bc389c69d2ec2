# The la3d image: one binary, `la3d`, whose subcommands are the coordinator (`serve`) and
# the worker (`work`). Build from the repository root:
#   docker build -f deploy/Dockerfile -t la3d .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p la3d

# ONNX Runtime for the in-process ONNX backend: the PyPI wheel's shared library (the
# version scripts/setup-onnx pins), loaded by `ort` at run time.
FROM python:3.11-slim-bookworm AS onnxruntime
RUN pip install --no-cache-dir --target /opt/ort onnxruntime==1.31.1 \
    && cp /opt/ort/onnxruntime/capi/libonnxruntime.so.1.31.1 /libonnxruntime.so.1.31.1

# The review page's libraries (three.js), from npm as services/coordinator/web pins them;
# the coordinator reads them at request time from LA3D_WEB_ASSETS.
FROM node:20-bookworm-slim AS web
WORKDIR /web
COPY services/coordinator/web/package.json services/coordinator/web/package-lock.json ./
RUN npm ci --no-audit --no-fund

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 la3d
COPY --from=build /src/target/release/la3d /usr/local/bin/la3d
COPY --from=onnxruntime /libonnxruntime.so.1.31.1 /usr/local/lib/libonnxruntime.so.1.31.1
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so.1.31.1
COPY --from=web /web/node_modules /usr/local/share/la3d/web/node_modules
ENV LA3D_WEB_ASSETS=/usr/local/share/la3d/web
USER la3d
WORKDIR /data
ENTRYPOINT ["la3d"]
CMD ["--help"]
