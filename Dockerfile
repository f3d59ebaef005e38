# One image for the API, the workers and the migrations (the command differs).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app

# gcc: the CAV example compiles its MPC's SQP solver at first use (it falls back to the slower
# uncompiled solver without a compiler).
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

# torch first, pinned, from the CPU index (the default index would pull the CUDA build).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY ctxcore ./ctxcore
COPY services ./services
COPY migrations ./migrations
COPY examples ./examples
RUN pip install -e . && useradd --create-home ctx
USER ctx

EXPOSE 8000
# The API upgrades the schema at start too; compose runs `ctx db upgrade` before it anyway.
CMD ["ctx", "serve", "--host", "0.0.0.0", "--port", "8000"]
