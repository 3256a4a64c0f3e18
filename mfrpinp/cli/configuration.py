"""What a deployment is configured with: the effective config (``config``) and the key pair
that signs weights and quantiles (``keys``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from mfrpinp.cli.common import configured, fail
from mfrpinp.config import Config


def keys(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the key pair.")],
    name: Annotated[str, typer.Option(help="File name stem: NAME.key and NAME.pub.")] = "model",
    force: Annotated[bool, typer.Option(help="Replace an existing pair.")] = False,
    owner: Annotated[
        int | None,
        typer.Option(help="chown both files to this uid (1000: the containers' user)."),
    ] = None,
) -> None:
    """Make an Ed25519 key pair that signs weights and quantiles (security section).

    NAME.key (mode 0600) goes to the trainer and calibrator as security.signing_key; NAME.pub
    goes to every inference as one of security.trusted_keys. `mfrpinp up` makes its own pair
    per run; this is for compose and the split deployment (docs/deployment.md).
    """
    from mfrpinp.io.keys import generate_keypair, key_id_of_file

    try:
        priv, pub = generate_keypair(out, name, force)
        if owner is not None:
            for p in (priv, pub):
                os.chown(p, owner, -1)  # the key stays mode 600, readable by that uid only
    except OSError as exc:  # cannot write or chown (a KeyFileError is mapped like any other)
        fail(str(exc))
    typer.echo(f"wrote {priv} (private, mode 600) and {pub} (key id {key_id_of_file(pub)})")
    typer.echo(f"trainer, calibrator: --set security.signing_key={priv}")
    typer.echo(f"inference:           --set 'security.trusted_keys=[\"{pub}\"]'")


@configured("config", log_level="warning", log_option=False)
def show_config(cfg: Config) -> None:
    """Print the effective configuration (defaults + file + env + --set) as YAML."""
    import yaml

    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    typer.echo(f"# fingerprint: {cfg.fingerprint()}")
