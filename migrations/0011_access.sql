-- Access control (docs/access.md): who owns an upload or a bundle, browser sessions,
-- and the audit log.

-- The token that created an upload or a bundle; an uploader sees only its own. NULL
-- for rows made before tokens were checked (engineers and admins see those).
ALTER TABLE upload ADD COLUMN owner_token_id bigint REFERENCES api_token (id);
ALTER TABLE bundle ADD COLUMN owner_token_id bigint REFERENCES api_token (id);

-- A browser's session, opened by logging in with a token: it acts as that token until
-- it expires, is ended (log out), or the token is revoked or expires. Only SHA-256s
-- of the cookie's secret and of the CSRF token are stored.
CREATE TABLE browser_session (
    id            bigserial PRIMARY KEY,
    token_id      bigint NOT NULL REFERENCES api_token (id),
    secret_sha256 bytea NOT NULL UNIQUE CHECK (length(secret_sha256) = 32),
    csrf_sha256   bytea NOT NULL CHECK (length(csrf_sha256) = 32),
    created_at    timestamptz NOT NULL DEFAULT now(),
    expires_at    timestamptz NOT NULL,
    last_seen_at  timestamptz NOT NULL DEFAULT now(),
    ended_at      timestamptz
);

-- Every state-changing request of a known caller and every login attempt: who, what,
-- on which target, when, and how it ended (the HTTP status).
CREATE TABLE audit_event (
    id             bigserial PRIMARY KEY,
    at             timestamptz NOT NULL DEFAULT now(),
    actor_token_id bigint REFERENCES api_token (id),
    -- The token's label then (labels are not unique; the id is the identity).
    actor_label    text,
    client_addr    text,
    method         text NOT NULL,
    -- The route's template (`/api/v1/uploads/{id}`) and the path asked for.
    route          text NOT NULL,
    target         text NOT NULL,
    status         smallint NOT NULL,
    request_id     text
);
CREATE INDEX audit_event_actor ON audit_event (actor_token_id, id);
