# The dispatcher service: API, simulation and dashboard on the embedded defaults.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    DISPATCHER_DATABASE_URL=sqlite:////data/dispatcher.db

WORKDIR /srv/dispatcher
COPY pyproject.toml README.md ./
COPY allocation ./allocation
COPY control ./control
COPY sim ./sim
COPY app ./app
COPY scenarios ./scenarios
COPY migrations ./migrations
RUN pip install . \
    && useradd --system --create-home --uid 10001 dispatcher \
    && mkdir -p /data && chown dispatcher /data

USER dispatcher
# the tick's compiled parts into this user's numba cache, so no container compiles them
RUN cd / && python -c "from sim.executor import warm_kernels; from allocation import _kernel; \
    warm_kernels(); _kernel.warm()"
VOLUME ["/data"]
EXPOSE 8000 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request, sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"
CMD ["dispatcher", "serve", "--host", "0.0.0.0"]
