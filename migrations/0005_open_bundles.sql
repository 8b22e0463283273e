-- Open bundles (docs/upload.md): a client may create a bundle before its uploads are
-- complete, so that the ingest follows the files as they arrive, and seals it with its
-- digests once every byte is sent.  NULL while open; bundles before this were created
-- from complete uploads, sealed at creation.
ALTER TABLE bundle ADD COLUMN sealed_at timestamptz;
UPDATE bundle SET sealed_at = created_at;
COMMENT ON COLUMN bundle.sealed_at IS
    'when the client sealed the bundle (every upload complete, digests checked); NULL while open';
