# One image for every mfrpinp service; compose picks the service with its command.
#
# BASE_IMAGE: any Debian-like image whose `python3`/`python` is Python 3.11 with pip (default
# python:3.11-slim; scripts/compose-test builds a debootstrap one where no registry is reachable).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

# EXTRAS: the optional dependency groups installed. "model" (default: one image for every
# service) brings torch; the robot's image (compose.robot.yaml) builds with EXTRAS=ros: its
# services (router, sensors, inference) serve the model in numpy and import no torch.
ARG EXTRAS=model
# Where torch comes from: by default the CPU wheel from PyTorch's index (PyPI's Linux wheel
# pulls several GB of CUDA); e.g. "--find-links http://127.0.0.1:8000/" for a local wheel.
ARG TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"

# Few layers, metadata first: on a copy-on-write-less storage driver (vfs) every step copies the
# whole filesystem, so the steps after the big install are as few as possible.
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# 7447: a router's plain-TCP port for the services next to it; 7448: the workstation router's
# mutual-TLS port for the robot link (compose.*.yaml).
EXPOSE 7447/tcp 7448/tcp
ENTRYPOINT ["mfrpinp"]
CMD ["--help"]
# The build context is the project less what .dockerignore leaves out (tests, keys, certs, ...).
# Once installed, the sources go: a `python` started in /app would import them instead of the
# installed package (whose mfrpinp.schemas lives in schemas/). config/ stays (the default config).
COPY . ./
# uid 1000: the split deployment mounts certs/ read-only; its keys are mode 600, so generate them
# with `scripts/gen-certs --owner 1000` (docs/deployment.md). /data: the trainer's state (a named
# volume in compose starts as a copy of it, owned by that user).
RUN set -e; \
    case ",$EXTRAS," in *,model,*) \
      pip install -c constraints.txt $TORCH_PIP_ARGS torch;; esac; \
    pip install -c constraints.txt ".${EXTRAS:+[$EXTRAS]}"; \
    rm -rf build mfrpinp schemas services ./*.egg-info; \
    useradd --create-home --uid 1000 mfrpinp; \
    mkdir -p /data; chown mfrpinp /data
USER mfrpinp
