"""schemathesis hooks of scripts/api-fuzz: a serializer for tus PATCH bodies
(application/offset+octet-stream, raw bytes), which schemathesis has none for."""
import schemathesis


@schemathesis.serializer("application/offset+octet-stream")
def offset_octet_stream(ctx, value):
    if isinstance(value, bytes):
        return value
    return str(value).encode()
