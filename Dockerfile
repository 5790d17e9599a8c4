# dvf image: the project installed from this checkout, run as a non-root user.
# BASE defaults to the slim official Python image; tests build on a local Debian base instead
# (no registry is reachable there): docker build --build-arg BASE=dvf-base:local .
ARG BASE=python:3.11-slim
FROM ${BASE}
RUN useradd --create-home --uid 10001 dvf && mkdir -p /runs && chown dvf /runs
WORKDIR /opt/dvf
COPY pyproject.toml README.md ./
COPY dvf ./dvf
COPY plant ./plant
COPY node_agent ./node_agent
COPY orchestrator ./orchestrator
COPY configs ./configs
RUN python3 -m pip install --no-cache-dir . && python3 -c "import dvf, zenoh"
ENV DVF_CONFIG_DIR=/opt/dvf/configs
USER dvf
ENTRYPOINT []
CMD ["dvf", "--help"]
