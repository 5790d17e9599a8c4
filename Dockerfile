# dvf image: the project installed from this checkout, run as a non-root user.
# BASE defaults to the slim official Python image (pip then fetches from PyPI). Where no registry
# or PyPI is reachable from a build, deploy/build-images.sh makes a Debian base with debootstrap
# and fills wheelhouse/ on the host, and the image installs from those wheels only.
ARG BASE=python:3.11-slim
FROM ${BASE}
RUN useradd --create-home --uid 10001 dvf && mkdir -p /runs && chown dvf /runs
WORKDIR /opt/dvf
COPY wheelhouse/ ./wheelhouse/
COPY pyproject.toml README.md LICENSE ./
COPY dvf ./dvf
COPY plant ./plant
COPY node_agent ./node_agent
COPY orchestrator ./orchestrator
COPY configs ./configs
# The example agents, so that `dvf compose --agent examples/agents/sarsa.py:Sarsa` finds its file in the image.
COPY examples ./examples
# A venv: Debian's python3 refuses system-wide pip installs (PEP 668); the slim image does not care.
# The plant runs its kernels compiled (dvf/kernel.py; nodes run them interpreted): compile them
# here (from /, so that the installed modules are the ones compiled), into a cache the image keeps: a plant
# container then starts without compiling them first.
ENV PATH=/opt/venv/bin:$PATH DVF_CONFIG_DIR=/opt/dvf/configs NUMBA_CACHE_DIR=/opt/dvf/numba-cache
RUN python3 -m venv /opt/venv \
 && if ls wheelhouse/dvf-*.whl >/dev/null 2>&1; then \
      /opt/venv/bin/pip install --no-cache-dir --no-index --find-links wheelhouse dvf; \
    else /opt/venv/bin/pip install --no-cache-dir .; fi \
 && /opt/venv/bin/python -c "import dvf, zenoh" && rm -rf wheelhouse \
 && (cd / && /opt/venv/bin/python -c "from plant.sim import warm_kernels; warm_kernels()") \
 && chown -R dvf /opt/dvf/numba-cache
USER dvf
CMD ["dvf", "--help"]
