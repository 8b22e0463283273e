-- Detection (docs/detection.md, crates/db/src/models.rs, crates/db/src/detections.rs):
-- detector models, a trip's processing and its detections.

CREATE TYPE model_state AS ENUM (
    'training', -- its train_model job runs (or waits)
    'ready',    -- trained; can be activated
    'failed',   -- training failed; failure says why
    'active'    -- the model new trips are processed with (at most one)
);

-- A detector model: a versioned artefact. `detector` is detect::detector::Detector as
-- JSON (feature definition and version, standardisation, coefficients, threshold,
-- screen and post-filter settings); `dataset` the definition it was trained from;
-- `provenance` the trips and campaigns read and the patches per class; `report` the
-- training report (penalty search, out-of-fold confusion, false alarms).
CREATE TABLE detector_model (
    id              bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name            text NOT NULL CHECK (name <> ''),
    state           model_state NOT NULL DEFAULT 'training',
    feature_version integer NOT NULL,
    dataset         jsonb NOT NULL,
    -- Activate once trained (the default model of a fresh install).
    activate_when_ready boolean NOT NULL DEFAULT false,
    job_id          bigint,
    provenance      jsonb,
    report          jsonb,
    detector        jsonb,
    failure         text,
    created_at      timestamptz NOT NULL DEFAULT now(),
    finished_at     timestamptz,
    activated_at    timestamptz,
    CHECK ((state IN ('ready', 'active')) = (detector IS NOT NULL)),
    CHECK ((state = 'failed') = (failure IS NOT NULL))
);
CREATE UNIQUE INDEX detector_model_one_active ON detector_model ((true)) WHERE state = 'active';

-- A trip's processing: the job whose result counts (a newer request supersedes an
-- older job, whose commit then changes nothing), and the result last committed.
CREATE TABLE trip_processing (
    trip_id            bigint PRIMARY KEY REFERENCES trip (id) ON DELETE CASCADE,
    job_id             bigint NOT NULL,
    requested_model_id bigint NOT NULL REFERENCES detector_model (id),
    requested_at       timestamptz NOT NULL DEFAULT now(),
    -- Why the requested processing failed (null while it runs or once it committed).
    failure            text,
    -- The detections in trip_detection were made by this model, at this time.
    model_id           bigint REFERENCES detector_model (id),
    processed_at       timestamptz,
    -- Counts, coverage (where positions were missing), timings.
    summary            jsonb
);

-- The detections of a trip's last committed processing, replaced as a whole.
CREATE TABLE trip_detection (
    trip_id           bigint NOT NULL REFERENCES trip (id) ON DELETE CASCADE,
    seq               integer NOT NULL CHECK (seq >= 0),
    model_id          bigint NOT NULL REFERENCES detector_model (id),
    channel           integer NOT NULL CHECK (channel >= 0),
    t_s               double precision NOT NULL,
    line              text NOT NULL,
    track             text,
    -- SI inside: chainage in m.
    chainage_m        double precision NOT NULL,
    rail              text NOT NULL CHECK (rail IN ('left', 'right')),
    kind              text NOT NULL CHECK (kind IN ('squat', 'insulated_joint', 'weld')),
    probability       double precision NOT NULL CHECK (probability BETWEEN 0 AND 1),
    defect_score      double precision NOT NULL CHECK (defect_score BETWEEN 0 AND 1),
    peak_aba_m_per_s2 double precision NOT NULL,
    speed_m_s         double precision NOT NULL,
    -- Seen by another axle of the same rail too.
    confirmed         boolean NOT NULL,
    PRIMARY KEY (trip_id, seq)
);
CREATE INDEX trip_detection_place_idx ON trip_detection (line, rail, chainage_m);

-- A train_model or process_trip job that ends without its commit (discarded after
-- its attempts, cancelled, or completed without a result) fails what it was for, in
-- the transaction that ends the job, whichever process ended it.
CREATE FUNCTION detection_job_ended() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    reason text := CASE NEW.state
        WHEN 'cancelled' THEN 'cancelled'
        WHEN 'discarded' THEN format('failed %s time(s); the last error: %s', NEW.attempt,
                                     coalesce(NEW.errors -> -1 ->> 'error', 'none recorded'))
        ELSE 'ended without a result' END;
BEGIN
    IF NEW.kind = 'train_model' THEN
        UPDATE detector_model SET state = 'failed', finished_at = now(),
                                  failure = 'training ' || reason
         WHERE job_id = NEW.id AND state = 'training';
    ELSE
        UPDATE trip_processing SET failure = 'processing ' || reason
         WHERE job_id = NEW.id AND (processed_at IS NULL OR processed_at < requested_at)
           AND failure IS NULL;
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER detection_job_ended AFTER UPDATE OF state ON job
    FOR EACH ROW
    WHEN (NEW.kind IN ('train_model', 'process_trip')
          AND OLD.state IN ('available', 'running', 'blocked')
          AND NEW.state IN ('completed', 'discarded', 'cancelled'))
    EXECUTE FUNCTION detection_job_ended();
