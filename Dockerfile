# scara-insert: the planning service, to run beside a cell controller (docs/container.md).
#
#   docker build -t scara-insert .
#   podman build --format docker -t scara-insert .     # podman's default OCI format drops HEALTHCHECK
#   docker run --rm -p 8000:8000 -e SCARA_INSERT_WORKERS=2 scara-insert
#
# Build arguments:
#   BASE          a Debian-based image with python3 >= 3.11 and its venv module (default python:3.11-slim)
#   JIT_COMPILER  gcc (default): CasADi JIT-compiles the verifier's right-hand sides at run time, so
#                 the run-time image keeps gcc and libc6-dev; none: no compiler in the image and the
#                 verifier runs interpreted (same results, about 9x slower per verification).
ARG BASE=python:3.11-slim

# --- build stage: pip, setuptools and the wheel build live only here ------------------------------
FROM ${BASE} AS build
WORKDIR /src
COPY pyproject.toml README.md constraints.txt ./
COPY solver ./solver
COPY schemas ./schemas
COPY app ./app
COPY container/trim_venv.py ./
# a regular (not editable) install: the run-time stage gets the venv alone, without /src
RUN python3 -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir -c constraints.txt .
RUN /opt/venv/bin/python -c "import casadi, app.main; print('casadi', casadi.__version__)" \
    && /opt/venv/bin/pip uninstall -y -q pip setuptools wheel \
    && python3 trim_venv.py /opt/venv

# --- run-time stage ----------------------------------------------------------------------------
FROM ${BASE}
ARG JIT_COMPILER=gcc
RUN if [ "$JIT_COMPILER" != none ]; then \
        apt-get update && apt-get install -y --no-install-recommends "$JIT_COMPILER" libc6-dev \
        && apt-get clean && rm -rf /var/lib/apt/lists/*; \
    fi \
    && useradd --create-home --uid 10001 scara
COPY --from=build /opt/venv /opt/venv
ENV PATH="/opt/venv/bin:$PATH" \
    SCARA_INSERT_HOST=0.0.0.0 \
    SCARA_INSERT_PORT=8000 \
    SCARA_INSERT_JIT_COMPILER=${JIT_COMPILER} \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
USER scara
# a writable working directory (CasADi's JIT writes its generated sources there)
WORKDIR /home/scara
# the NLP's derivative libraries, the verifier's and step responses' integrators and the
# servo method's planning model for the default request, compiled once into the image's cache
# (~/.cache/scara-insert/jit, solver.model.cached_compiled and cached_jit): a container starts
# without the shooting method's ~30 s compile, the integrators' 16-21 s and the planning
# model's ~15 s
RUN if [ "$JIT_COMPILER" != none ]; then \
        python -c "from solver import nlp, planning_model, response, verify; \
from app.convert import to_domain; from schemas.plan import PlanRequest; \
nlp.warm_cache(); verify.prepare(); response.prepare(); req = PlanRequest(); \
robot, part, _ = to_domain(req); \
planning_model.prepare(robot, part, req.options.sample_period)"; \
    fi
EXPOSE 8000
# alive (GET /healthz); /readyz turns 200 once the solvers are built (about a minute)
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"
# workers: SCARA_INSERT_WORKERS (default: one per core); prints the page's address at start
CMD ["scara-insert", "serve"]
