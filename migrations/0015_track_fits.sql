-- Track fits (docs/simulations.md): a measured point receptance and the track the fit
-- starts from; once its job is done, the fit (parameters, uncertainties, band errors,
-- curves) and the fitted track, which scenarios name by id.
CREATE TABLE track_fit (
    id             bigserial PRIMARY KEY,
    -- {excitation, fit, track}: where it was measured, what to fit, the start track.
    request        jsonb NOT NULL,
    -- The parsed rows: [{frequency_hz, magnitude_m_per_n, phase_rad}].
    measured       jsonb NOT NULL,
    job_id         bigint REFERENCES job (id) ON DELETE SET NULL,
    owner_token_id bigint REFERENCES api_token (id),
    created_at     timestamptz NOT NULL DEFAULT now(),
    -- Set together, in the completion transaction of its job.
    finished_at    timestamptz,
    result         jsonb,
    track          jsonb,
    CHECK ((finished_at IS NULL) = (result IS NULL) AND (result IS NULL) = (track IS NULL))
);
