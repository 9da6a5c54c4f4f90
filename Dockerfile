# scara-insert: the planning service, to run beside a cell controller.
FROM python:3.11-slim

# A C compiler lets CasADi JIT-compile the verifier's ODE right-hand sides (~9x faster);
# without one the service still works, interpreted.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 scara
WORKDIR /srv/scara-insert
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY schemas ./schemas
COPY app ./app
# the README's install command
RUN python3 -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir -e .
ENV PATH="/opt/venv/bin:$PATH" \
    SCARA_INSERT_HOST=0.0.0.0 \
    SCARA_INSERT_PORT=8000 \
    PYTHONUNBUFFERED=1
USER scara
# a writable working directory (CasADi's JIT writes its generated sources there)
WORKDIR /home/scara
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"
# workers: SCARA_INSERT_WORKERS (default: one per core)
CMD ["scara-insert", "serve"]
