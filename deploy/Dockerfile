# vla-serve: a release build in a Rust image, run from a slim Debian image as a non-root
# user. Build from the repository root:
#
#   docker build -f deploy/Dockerfile -t vla-serve .
#   docker run -p 8000:8000 -p 50051:50051 -v /path/to/model:/models/model:ro \
#       -e VLA_MODEL=/models/model vla-serve
#
# Without a mounted model it serves the embedded `small` preset (untrained weights).

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin vla-serve \
    && cp target/release/vla-serve /usr/local/bin/vla-serve

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --uid 10001 --create-home --shell /usr/sbin/nologin vla \
    && mkdir -p /models && chown vla /models
COPY --from=build /usr/local/bin/vla-serve /usr/local/bin/vla-serve
# The demo policies (`--model demo`, `--model demo-smolvla`), where the binary looks for them.
COPY --from=build /src/models/demo /usr/local/share/vla-serve/models/demo
COPY --from=build /src/models/demo-smolvla /usr/local/share/vla-serve/models/demo-smolvla
USER vla
# A model directory (config.json, model.safetensors [, tokenizer.json,
# adaptor.safetensors]) goes under /models; set VLA_MODEL to it.
VOLUME ["/models"]
ENV VLA_MODEL=small \
    VLA_HTTP_ADDR=0.0.0.0:8000 \
    VLA_GRPC_ADDR=0.0.0.0:50051
# HTTP API, metrics and the openpi websocket; gRPC.
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
STOPSIGNAL SIGTERM
ENTRYPOINT ["vla-serve"]
CMD ["serve"]
