-- The bundle lifecycle under faults (docs/upload.md, crates/db/src/bundles.rs).

-- One PATCH at a time per upload: a PATCH claims the upload with a token and a lease
-- that it renews while its body streams; a second PATCH meanwhile is refused (409).
-- A claim whose server died lapses with its lease.
ALTER TABLE upload ADD COLUMN patch_token uuid, ADD COLUMN patch_expires_at timestamptz;

-- Why a failed bundle failed: the ingest's last error, or its cancellation.
ALTER TABLE bundle ADD COLUMN failure text;
CREATE INDEX bundle_pending_job_idx ON bundle (job_id) WHERE state IN ('queued', 'validating');

-- The `fail` transition: the one transition of a bundle's ingest job into a final
-- state (discarded after its attempts, cancelled, or completed without a verdict),
-- while the bundle names that job and has no verdict, leaves the bundle failed with
-- the reason and queues the deletion of its uploads, in the same transaction,
-- whichever process ended the job (a worker, the rescue sweep, a cancellation).  The
-- cleanup job's args are bundles::CleanupJob.
CREATE FUNCTION bundle_ingest_ended() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    failed_id bigint;
BEGIN
    UPDATE bundle SET
        state = 'failed',
        finished_at = now(),
        failure = CASE NEW.state
            WHEN 'cancelled' THEN 'the ingest was cancelled'
            WHEN 'discarded' THEN format('the ingest failed %s time(s); the last error: %s',
                                         NEW.attempt,
                                         coalesce(NEW.errors -> -1 ->> 'error', 'none recorded'))
            ELSE 'the ingest ended without a verdict' END
     WHERE job_id = NEW.id AND state IN ('queued', 'validating')
    RETURNING id INTO failed_id;
    IF failed_id IS NOT NULL THEN
        INSERT INTO job (kind, args, unique_key)
        VALUES ('ingest_cleanup',
                jsonb_build_object('bundle_id', failed_id),
                'ingest_cleanup:' || failed_id)
        ON CONFLICT (unique_key) WHERE unique_key IS NOT NULL
                                   AND state IN ('available', 'running', 'blocked')
        DO NOTHING;
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER bundle_ingest_ended AFTER UPDATE OF state ON job
    FOR EACH ROW
    WHEN (NEW.kind = 'ingest'
          AND OLD.state IN ('available', 'running', 'blocked')
          AND NEW.state IN ('completed', 'discarded', 'cancelled'))
    EXECUTE FUNCTION bundle_ingest_ended();
