"""``policy ...``: inspect an ONNX policy against the contract."""

from __future__ import annotations

import sys

import click

from .base import _load, config_option, main



@main.group()
def policy():
    """ONNX policies and their mjlab contract."""


@policy.command("inspect")
@click.argument("file", type=click.Path(dir_okay=False))
@config_option
def policy_inspect(file, config_path):
    """Print the observation/action contract of FILE and check it against the robot."""
    from ..control.contract import ContractError, verify_against_config
    from ..control.policy import Policy
    config = _load(config_path)
    p = Policy.load(file, set(config.joints), config.policy.contract)
    click.echo(p.contract.describe())
    try:
        verify_against_config(p.contract, config)
        click.echo("matches the robot description")
    except ContractError as e:
        click.echo(str(e))
        sys.exit(1)
