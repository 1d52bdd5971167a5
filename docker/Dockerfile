# hairsim: one image for every role (server, router, worker, recorder); the command picks it.
# Build from the repository root:  docker build -f docker/Dockerfile -t hairsim:latest .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    UV_LINK_MODE=copy \
    UV_COMPILE_BYTECODE=1 \
    UV_PROJECT_ENVIRONMENT=/opt/hairsim/.venv \
    NUMBA_CACHE_DIR=/opt/hairsim/numba-cache \
    OMP_WAIT_POLICY=PASSIVE \
    PATH=/opt/hairsim/.venv/bin:$PATH

RUN pip install uv \
 && useradd --create-home --uid 10001 --shell /usr/sbin/nologin hairsim

WORKDIR /opt/hairsim
# Dependencies first (a layer that survives source edits), exactly as locked.
COPY pyproject.toml uv.lock README.md ./
RUN uv sync --frozen --no-dev --no-install-project
COPY sim ./sim
COPY server ./server
COPY web ./web
COPY bench ./bench
COPY assets ./assets
RUN uv sync --frozen --no-dev

# Warm the Numba cache at build time so containers start in about a second instead of
# compiling for tens of seconds: cantilever (implicit, float64), wisp (pbd), and the
# default head scene (implicit, float32, ellipsoid collisions).
RUN hairsim run cantilever --seconds 0.01 \
 && hairsim run wisp --seconds 0.01 \
 && hairsim run head --seconds 0.01 \
 && chown -R hairsim:hairsim /opt/hairsim/numba-cache \
 && mkdir /recordings && chown hairsim:hairsim /recordings

USER hairsim
WORKDIR /home/hairsim
EXPOSE 7447 8080

# Healthy when the service answers on the bus and frames arrive (server containers);
# compose overrides it for the router, workers and recorder.
HEALTHCHECK --interval=30s --timeout=15s --start-period=120s --retries=3 \
  CMD hairsim probe --connect "${HAIRSIM_CONNECT:-tcp/127.0.0.1:7447}" \
      --name "${HAIRSIM_NAME:-head}" --seconds 1 --no-control --compact > /dev/null || exit 1

CMD ["hairsim", "serve", "head", "--headless", "--listen", "tcp/0.0.0.0:7447"]
