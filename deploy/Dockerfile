# The la3d image: one binary, `la3d`, whose subcommands are the coordinator (`serve`) and
# the worker (`work`). Build from the repository root:
#   docker build -f deploy/Dockerfile -t la3d .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p la3d

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 la3d
COPY --from=build /src/target/release/la3d /usr/local/bin/la3d
USER la3d
WORKDIR /data
ENTRYPOINT ["la3d"]
CMD ["--help"]
