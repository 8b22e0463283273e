-- Whole-file digests are the server's, not only the client's: upload.sha256 holds the
-- client's declared SHA-256 until the last byte arrives, and from completion on the
-- SHA-256 the server computed over the stored parts (set in the same UPDATE that
-- completes the upload, after checking it against a declared one). The ingest trusts
-- it instead of hashing the file again.
COMMENT ON COLUMN upload.sha256 IS
    'before completion: the client''s declared SHA-256 (hex) or NULL; once complete: the SHA-256 the server computed over the stored bytes';

-- A part's own SHA-256 is computed only when the client sent Upload-Checksum (tus
-- checksum extension): without it there is nothing to check it against.
ALTER TABLE upload_part ALTER COLUMN sha256 DROP NOT NULL;
