# One image for every mfrpinp service; compose picks the service with its command.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# torch: the CPU wheel from PyTorch's index (PyPI's Linux wheel pulls several GB of CUDA).
COPY constraints.txt pyproject.toml README.md ./
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY mfrpinp ./mfrpinp
COPY schemas ./schemas
COPY services ./services
COPY config ./config
RUN pip install -c constraints.txt ".[model]"

RUN useradd --create-home --uid 1000 mfrpinp && mkdir -p /data && chown mfrpinp /data
USER mfrpinp
VOLUME ["/data"]
ENTRYPOINT ["mfrpinp"]
CMD ["--help"]
