-- A bundle whose ingest ended without a verdict (its job discarded after its attempts,
-- or cancelled) is final: `failed`, with the reason (bundle.failure, 0007), its uploads
-- deleted.  A value added to an enum cannot be used in the transaction that adds it,
-- so it comes in a migration of its own.
ALTER TYPE bundle_state ADD VALUE 'failed';
