# The ATGP prediction service. The steps are the README's, in the same words
# (tests/test_deploy.py checks that they stay so).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    ATGP_STORE=/srv/model_store \
    ATGP_HOST=0.0.0.0 \
    ATGP_PORT=8000 \
    ATGP_WORKERS=1

RUN useradd --create-home --uid 10001 atgp \
    && mkdir -p /srv/app /srv/model_store \
    && chown atgp:atgp /srv/model_store
WORKDIR /srv/app
COPY pyproject.toml README.md ./
COPY app ./app

# install: the README's install step
RUN python -m pip install --no-cache-dir .

USER atgp
# train: the default bundle, at build time, so that the image serves at once
RUN atgp train --preset default

EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/v2/health/ready' % os.environ.get('ATGP_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=2).status == 200 else 1)"]
# serve: the README's run command (workers from ATGP_WORKERS)
CMD ["atgp", "serve"]
