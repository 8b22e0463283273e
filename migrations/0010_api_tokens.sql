-- API tokens (docs/access.md): a role, a label, an expiry, who made it and when it was
-- last used. Only the SHA-256 of a token's secret is stored; the secret is shown once.
CREATE TYPE api_role AS ENUM ('viewer', 'uploader', 'engineer', 'admin');

CREATE TABLE api_token (
    id            bigserial PRIMARY KEY,
    label         text NOT NULL CHECK (length(label) BETWEEN 1 AND 100),
    role          api_role NOT NULL,
    secret_sha256 bytea NOT NULL UNIQUE CHECK (length(secret_sha256) = 32),
    created_at    timestamptz NOT NULL DEFAULT now(),
    created_by    text NOT NULL CHECK (length(created_by) BETWEEN 1 AND 100),
    expires_at    timestamptz,
    last_used_at  timestamptz,
    revoked_at    timestamptz
);
