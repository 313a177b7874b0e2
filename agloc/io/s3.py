"""The one place boto3 S3 clients are made: standard credential chain, checksums only when required.

boto3 >= 1.36 sends CRC checksum trailers by default, which several S3-compatible stores reject;
integrity comes from agloc's own sha256 (S3's multipart checksums are composite anyway).
Credentials never pass through here: boto3 finds them (environment, ~/.aws, instance role).
"""

from __future__ import annotations

from typing import Any


def s3_client(endpoint_url: str | None = None, region: str | None = None, *, timeout_s: float = 60.0,
              max_attempts: int = 8) -> Any:
    """A boto3 S3 client; ``max_attempts=1`` leaves retries to the caller (downloads resume themselves)."""
    import boto3
    from botocore.config import Config

    cfg = Config(request_checksum_calculation="when_required", response_checksum_validation="when_required",
                 connect_timeout=timeout_s, read_timeout=timeout_s, signature_version="s3v4",
                 retries={"max_attempts": max_attempts, "mode": "standard"})
    return boto3.client("s3", endpoint_url=endpoint_url, region_name=region, config=cfg)
