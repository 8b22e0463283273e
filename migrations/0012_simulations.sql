-- WERAN simulations run through the API (docs/simulations.md): the scenario as given,
-- the job that runs it, and once it is done its summary and where its results are.
-- Its state is its job's (queued, running, done, failed, cancelled).
CREATE TABLE simulation (
    id             bigserial PRIMARY KEY,
    scenario       jsonb NOT NULL,
    job_id         bigint REFERENCES job (id) ON DELETE SET NULL,
    owner_token_id bigint REFERENCES api_token (id),
    created_at     timestamptz NOT NULL DEFAULT now(),
    -- Set together, in the completion transaction of its job.
    finished_at    timestamptz,
    summary        jsonb,
    results_prefix text,
    CHECK ((summary IS NULL) = (results_prefix IS NULL) AND (summary IS NULL) = (finished_at IS NULL))
);
