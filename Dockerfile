# One image for every mfrpinp service; compose picks the service with its command.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# EXTRAS: the optional dependency groups installed. "model" (default: one image for every
# service) brings torch; the robot's image (compose.robot.yaml) builds with EXTRAS=ros: its
# services (router, sensors, inference) serve the model in numpy and import no torch.
ARG EXTRAS=model
# torch: the CPU wheel from PyTorch's index (PyPI's Linux wheel pulls several GB of CUDA).
COPY constraints.txt pyproject.toml README.md ./
RUN case ",$EXTRAS," in *,model,*) \
      pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0;; esac
COPY mfrpinp ./mfrpinp
COPY schemas ./schemas
COPY services ./services
COPY config ./config
RUN pip install -c constraints.txt ".${EXTRAS:+[$EXTRAS]}"

# uid 1000: the split deployment mounts certs/ read-only; its keys are mode 600, so generate them
# with `scripts/gen-certs --owner 1000` (docs/deployment.md).
RUN useradd --create-home --uid 1000 mfrpinp && mkdir -p /data && chown mfrpinp /data
USER mfrpinp
VOLUME ["/data"]
# 7447: a router's plain-TCP port for the services next to it; 7448: the workstation router's
# mutual-TLS port for the robot link (compose.*.yaml).
EXPOSE 7447/tcp 7448/tcp
ENTRYPOINT ["mfrpinp"]
CMD ["--help"]
