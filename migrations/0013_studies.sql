-- Parameter studies (docs/simulations.md): a grid of cases, each a simulation run by
-- its own job, all in one fan-out batch whose reduce job builds the study table.
CREATE TABLE study (
    id             bigserial PRIMARY KEY,
    -- The study as submitted (weran::grid::GridSpec) and its axes' paths in order.
    definition     jsonb NOT NULL,
    axes           jsonb NOT NULL,
    n_cases        integer NOT NULL CHECK (n_cases > 0),
    owner_token_id bigint REFERENCES api_token (id),
    batch_id       bigint REFERENCES job_batch (id),
    reduce_job_id  bigint REFERENCES job (id) ON DELETE SET NULL,
    created_at     timestamptz NOT NULL DEFAULT now(),
    -- Set together, in the completion transaction of the reduce job.
    finished_at    timestamptz,
    results_prefix text,
    CHECK ((finished_at IS NULL) = (results_prefix IS NULL))
);

ALTER TABLE simulation
    ADD COLUMN study_id    bigint REFERENCES study (id),
    ADD COLUMN case_index  integer,
    -- The case's value on each of the study's axes.
    ADD COLUMN coordinates jsonb,
    ADD CHECK ((study_id IS NULL) = (case_index IS NULL));
CREATE UNIQUE INDEX simulation_study_case ON simulation (study_id, case_index)
    WHERE study_id IS NOT NULL;
