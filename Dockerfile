# Minimal image; the service issue completes it (non-root user, HEALTHCHECK, server command).
FROM python:3.11-slim
WORKDIR /srv/scara-insert
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY schemas ./schemas
COPY app ./app
RUN pip install --no-cache-dir -e .
CMD ["scara-insert"]
