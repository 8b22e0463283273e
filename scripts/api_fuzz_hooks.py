"""schemathesis hooks of scripts/api-fuzz: a serializer for tus PATCH bodies
(application/offset+octet-stream, raw bytes), which schemathesis has none for."""
import schemathesis


@schemathesis.serializer("application/offset+octet-stream")
def offset_octet_stream(ctx, value):
    if isinstance(value, bytes):
        return value
    return str(value).encode()


@schemathesis.hook
def before_call(ctx, case, **kwargs):
    """A schema-valid login carries the fuzzer's own token (SQUATWATCH_FUZZ_TOKEN):
    any string is a valid token by the schema, but only an issued one logs in, so the
    generated ones would all be refused."""
    import os

    op = ctx.operation
    token = os.environ.get("SQUATWATCH_FUZZ_TOKEN")
    if (
        token
        and op is not None
        and op.method.upper() == "POST"
        and op.path == "/api/v1/session"
        and case.meta is not None
        and case.meta.generation.mode.is_positive
        and isinstance(case.body, dict)
        and isinstance(case.body.get("token"), str)
    ):
        case.body["token"] = token
