"""What makes a session log self-contained: a unique file name, the policy file embedded as an MCAP
attachment, and the provenance metadata (software version, policy SHA-256, simulated or real).

Kept apart from the recorder so the recorder's file-opening code only calls these two functions."""

from __future__ import annotations

import hashlib
import os
import time

POLICY_ATTACHMENT = "policy.onnx"
PROVENANCE = "provenance"


def software_version() -> str:
    try:
        from importlib.metadata import version
        return version("spiderbot_rt")
    except Exception:  # running from a source tree that is not installed
        from .. import __version__
        return __version__


def sha256_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def open_unique(directory: str, index: int):
    """(path, file) for a new log: named by the wall clock (a simulated clock would say 1970), created
    exclusively, so two recorders started in the same second never overwrite each other."""
    stamp = time.strftime("spiderbot-%Y%m%d-%H%M%S", time.gmtime())
    n = 0
    while True:
        suffix = f"-{n}" if n else ""
        path = os.path.join(directory, f"{stamp}-{index:03d}{suffix}.mcap")
        try:
            return path, open(path, "xb")
        except FileExistsError:
            n += 1


def write_provenance(writer, t_ns: int, policy_file: str, simulated: bool) -> None:
    """The policy file as an attachment and the provenance metadata record."""
    digest = ""
    if policy_file and os.path.isfile(policy_file):
        with open(policy_file, "rb") as f:
            data = f.read()
        digest = hashlib.sha256(data).hexdigest()
        writer.add_attachment(log_time=t_ns, create_time=t_ns, name=POLICY_ATTACHMENT,
                              media_type="application/octet-stream", data=data)
    writer.add_metadata(PROVENANCE, {"software_version": software_version(), "policy_sha256": digest,
                                     "policy_file": str(policy_file or ""),
                                     "simulated": "true" if simulated else "false"})
