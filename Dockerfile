# syntax=docker/dockerfile:1
# One image for both roles: `oilpipe plant` and `oilpipe controller`.
# Config, users and certificates are mounted at run time (/etc/oilpipe, /var/lib/oilpipe/pki),
# never baked in.

# The base by digest (a tag moves): the manifest-list digest of python:3.11-slim-bookworm as recorded on
# 2026-12-15 (not checkable on the build machine here, which reaches no container registry). To move it:
#   docker buildx imagetools inspect python:3.11-slim-bookworm --format '{{json .Manifest.Digest}}'
ARG PYTHON_IMAGE=python:3.11-slim-bookworm@sha256:a83ba18aef0f865b1a4a611c2cf460fe446f2795673bbb9fe43be570439e3b39
ARG OILPIPE_VERSION=0.1.0

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml setup.py MANIFEST.in README.md ./
# config/ only for the wheel's package data (oilline/defaults: the built-in scenarios and defaults);
# the final image reads its config from /etc/oilpipe, which stays empty until mounted.
COPY config ./config
COPY oilline ./oilline
COPY oilpipe ./oilpipe
COPY controller ./controller
COPY plant_sim ./plant_sim
# Wheels for the project and every dependency; the final stage installs from them with no compiler.
RUN pip wheel --wheel-dir /wheels . \
    && sha256sum /wheels/*.whl > /wheels.sha256

FROM ${PYTHON_IMAGE}
ARG OILPIPE_VERSION
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    OILPIPE_CONFIG_DIR=/etc/oilpipe \
    MPLCONFIGDIR=/tmp/matplotlib
# The wheels' checksums: a record of what is installed and, being a COPY (content-hashed),
# what makes a layer cache redo the install when the wheels change. Buildah (podman 4.3) keys
# the RUN below on its text only, not on the content of the stage it mounts.
COPY --from=build /wheels.sha256 /usr/local/share/oilpipe/wheels.sha256
# The wheels are bind-mounted from the build stage for this one step only: a COPY of them
# would stay in the image as a layer of its own (~90 MB) even after an `rm -rf /wheels`.
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels "oilpipe==${OILPIPE_VERSION}" \
    && useradd --system --uid 10001 --user-group --home-dir /var/lib/oilpipe --create-home oilpipe \
    && mkdir -p /etc/oilpipe /var/lib/oilpipe/pki /var/lib/oilpipe/data \
    && chown -R oilpipe:oilpipe /var/lib/oilpipe
USER 10001:10001
WORKDIR /var/lib/oilpipe
VOLUME ["/var/lib/oilpipe/data", "/var/lib/oilpipe/pki"]
# 4840 dispatch OPC UA (controller), 5020 Modbus TCP and 4841 OPC UA (plant), 9108 metrics + health
# (controller: [telemetry] port of config/service.toml, the HEALTHCHECK's port)
EXPOSE 4840 4841 5020 9108
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:9108/healthz', timeout=2).status == 200 else 1)"]
ENTRYPOINT ["oilpipe"]
CMD ["controller", "--config", "/etc/oilpipe/service.toml"]
