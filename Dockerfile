# syntax=docker/dockerfile:1
# The ATGP prediction service: the README's install, train and serve steps, in two stages.
# The build stage installs from the lock (every package pinned, with hashes) and trains the
# default bundle; the runtime stage holds the virtual environment and the store, owned by
# root and read-only to the serving user (bundles are published by the trainer, never by
# the service).
#
# The base image is pinned by digest: python:3.11-slim's multi-architecture index. To move
# it, pull the new tag and take its digest (`docker buildx imagetools inspect
# python:3.11-slim`), then pass --build-arg PYTHON_IMAGE=python:3.11-slim@sha256:<digest>.
ARG PYTHON_IMAGE=python:3.11-slim@sha256:a630a63cdb314e2d138a2fca3e375e319e8568346ffafac5b980f888630ac4f1

FROM ${PYTHON_IMAGE} AS build
ENV PYTHONDONTWRITEBYTECODE=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY requirements/service.lock.txt requirements/
# install: the README's install step, into a virtual environment the runtime stage copies
RUN python -m venv /opt/atgp \
    && /opt/atgp/bin/pip install --no-cache-dir --require-hashes --no-deps -r requirements/service.lock.txt
COPY pyproject.toml README.md ./
COPY app ./app
RUN /opt/atgp/bin/pip install --no-cache-dir --no-deps --no-build-isolation . \
    && /opt/atgp/bin/pip check
# train: the default bundle, at build time, so that the image serves at once. Signed when the
# build is given the trainer's private key as a secret, which never enters a layer:
#   docker build --secret id=atgp_signing_key,src=keys/atgp.key -t ur5-atgp .
# Without it the bundle is unsigned (the build says so, and so does the service at startup).
# The service verifies with the public half only: mount it and set ATGP_VERIFY_KEY_FILE
# (docs/bundles.md, "The image").
RUN --mount=type=secret,id=atgp_signing_key,required=false \
    if [ -f /run/secrets/atgp_signing_key ]; then export ATGP_SIGNING_KEY_FILE=/run/secrets/atgp_signing_key; \
    else echo "no atgp_signing_key build secret: the bundle is unsigned"; fi \
    && ATGP_STORE=/srv/model_store /opt/atgp/bin/atgp train --preset default

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/atgp/bin:$PATH \
    ATGP_STORE=/srv/model_store \
    ATGP_HOST=0.0.0.0 \
    ATGP_PORT=8000 \
    ATGP_WORKERS=1
COPY --from=build /opt/atgp /opt/atgp
COPY --from=build /srv/model_store /srv/model_store
RUN useradd --create-home --uid 10001 atgp \
    && chmod -R a+rX,go-w /srv/model_store
USER atgp
WORKDIR /home/atgp

EXPOSE 8000
# 0.0.0.0 needs API keys (atgp serve refuses otherwise): mount the keys file as a secret and name
# it, e.g. -v "$PWD/secrets:/run/secrets/atgp:ro" -e ATGP_API_KEYS_FILE=/run/secrets/atgp/keys.json
# (docs/deploy.md). The health check below asks /v2/health/ready, which needs no key.
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/v2/health/ready' % os.environ.get('ATGP_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=2).status == 200 else 1)"]
# serve: the README's run command (workers from ATGP_WORKERS)
CMD ["atgp", "serve"]
