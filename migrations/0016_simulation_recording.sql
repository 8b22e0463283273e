-- A simulation's ABA in the recording-store layout (docs/recording-store.md), so its
-- spectrogram tiles and traces are drawn as a trip channel's are. Set in the simulate
-- job's completion transaction; NULL for simulations completed before it existed.
ALTER TABLE simulation
    ADD COLUMN aba_digest         text,
    ADD COLUMN aba_sample_rate_hz double precision CHECK (aba_sample_rate_hz > 0),
    ADD COLUMN aba_samples        bigint CHECK (aba_samples >= 0),
    ADD COLUMN aba_envelope_levels integer CHECK (aba_envelope_levels >= 0),
    ADD CHECK ((aba_digest IS NULL) = (aba_samples IS NULL)
           AND (aba_digest IS NULL) = (aba_sample_rate_hz IS NULL)
           AND (aba_digest IS NULL) = (aba_envelope_levels IS NULL));
