# gmmbo service image: `gmmbo serve` on 0.0.0.0:8000 with CPU-only torch.
#
#   docker build -t gmmbo .
#   docker run -p 8000:8000 -v gmmbo-data:/data \
#     -e GMMBO_API_KEYS="$(python -c 'import secrets; print(secrets.token_urlsafe(32))')" gmmbo
#
# Listening on 0.0.0.0 without API keys is refused by `gmmbo serve`: set GMMBO_API_KEYS (one
# key or a comma-separated list, each at least 16 characters). Only on a trusted network,
# append `--allow-open` to `docker run ... gmmbo` instead. The default database is SQLite in
# the /data volume (one replica); for several replicas set GMMBO_DATABASE_URL to PostgreSQL
# (see docker-compose.yml).

FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# CPU torch first, from the PyTorch CPU index: resolved from PyPI, torch would pull the CUDA
# build (gigabytes). `.[service]` pins torch==2.13.0, which this 2.13.0+cpu wheel satisfies.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /src
COPY pyproject.toml README.md ./
# gmmbo/ holds links to the four folders; the wheel pip builds holds gmmbo/ with real files.
COPY gmmbo ./gmmbo
COPY client ./client
COPY commands ./commands
COPY service ./service
COPY simulator ./simulator
RUN pip install ".[service]"


FROM python:3.11-slim

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    GMMBO_DATABASE_URL=sqlite:////data/gmmbo.db \
    GMMBO_PORT=8000

COPY --from=build /opt/venv /opt/venv

RUN groupadd --system --gid 10001 gmmbo \
    && useradd --system --uid 10001 --gid gmmbo --home-dir /data --no-create-home gmmbo \
    && mkdir -p /data \
    && chown gmmbo:gmmbo /data
VOLUME ["/data"]
WORKDIR /data
USER gmmbo

EXPOSE 8000

# /healthz needs no API key; it answers 200 when the service and its database do.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('GMMBO_PORT', '8000'), timeout=4)"]

# Arguments given to `docker run IMAGE ...` are appended (e.g. --log-level debug).
ENTRYPOINT ["gmmbo", "serve", "--host", "0.0.0.0"]
CMD []
