# AFMTune: API + dashboard (+ the simulated scanner) in one slim image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    AFM_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba-cache

# gcc is not needed: numpy, scipy, numba, rocket-fft and friends ship wheels.
RUN useradd --create-home --uid 10001 afm \
    && mkdir -p /data /tmp/numba-cache \
    && chown afm:afm /data /tmp/numba-cache

WORKDIR /app
COPY pyproject.toml README.md ./
COPY afmcore ./afmcore
COPY server ./server
COPY frontend ./frontend
COPY bridge ./bridge
COPY afmtune ./afmtune
RUN pip install ".[server,ui]"

USER afm
VOLUME ["/data"]
EXPOSE 8000 8080

HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=2).status == 200 else 1)"

# Inside the container the API must listen on all interfaces; publish ports explicitly.
CMD ["afmtune", "serve", "--host", "0.0.0.0", "--port", "8000", "--ui-port", "8080", "--scanner", "sim", "--data-dir", "/data"]
