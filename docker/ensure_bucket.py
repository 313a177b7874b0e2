"""Create the release bucket when it is missing: the compose stack's one-shot ``bucket-init`` service.

The worker publishes ``full-release`` runs to ``s3://agloc-releases/...`` and never creates buckets
itself (a typo in a deployment must not silently create a new bucket), so the stack makes the one
bucket it needs before the worker starts. Idempotent: an existing bucket owned by these keys is left
alone, so the service exits 0 on every ``docker compose up``.

Uses agloc's S3 client (checksums only when required, standard retries) and the standard AWS
credential chain; the endpoint comes from ``--endpoint-url`` or ``AWS_ENDPOINT_URL_S3``.

    python docker/ensure_bucket.py [BUCKET] [--endpoint-url URL]
"""

from __future__ import annotations

import argparse
import os
import sys

from agloc.errors import StorageError
from agloc.io.s3 import s3_client

DEFAULT_BUCKET = "agloc-releases"


def ensure_bucket(bucket: str, endpoint_url: str | None = None, region: str | None = None) -> bool:
    """Create ``bucket`` unless it exists; True when this call created it.

    Raises StorageError when the store refuses the keys or the bucket belongs to someone else.
    """
    from botocore.exceptions import BotoCoreError, ClientError

    where = endpoint_url or os.environ.get("AWS_ENDPOINT_URL_S3") or "AWS"
    client = s3_client(endpoint_url, region)
    try:
        client.head_bucket(Bucket=bucket)
        return False
    except ClientError as exc:
        status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
        if status == 403:
            raise StorageError(
                f"s3://{bucket} at {where}: access denied (HTTP 403). Either the keys are wrong "
                "(docker/.env: the store's AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY and the worker's are "
                "the same pair) or the bucket exists and belongs to another account") from exc
        if status != 404:
            raise StorageError(f"s3://{bucket} at {where}: HEAD bucket failed: {exc}") from exc
    except BotoCoreError as exc:
        raise StorageError(f"s3://{bucket}: cannot reach the object store at {where}: {exc}") from exc
    try:
        client.create_bucket(Bucket=bucket)
    except ClientError as exc:
        code = exc.response.get("Error", {}).get("Code", "")
        if code == "BucketAlreadyOwnedByYou":  # created concurrently by another init: fine
            return False
        raise StorageError(f"s3://{bucket} at {where}: cannot create the bucket ({code or exc})") from exc
    except BotoCoreError as exc:
        raise StorageError(f"s3://{bucket}: cannot reach the object store at {where}: {exc}") from exc
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bucket", nargs="?", default=os.environ.get("AGLOC_RELEASE_BUCKET", DEFAULT_BUCKET),
                    help="bucket name (default: $AGLOC_RELEASE_BUCKET or agloc-releases)")
    ap.add_argument("--endpoint-url", default=None, help="S3 endpoint (default: $AWS_ENDPOINT_URL_S3)")
    args = ap.parse_args(argv)
    try:
        created = ensure_bucket(args.bucket, args.endpoint_url)
    except StorageError as exc:
        print(f"ensure_bucket: {exc}", file=sys.stderr)
        return 1
    print(f"ensure_bucket: s3://{args.bucket} {'created' if created else 'already exists'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
