-- How a done simulation's results are laid out in the blob store (docs/simulations.md):
-- 'columns', one blob of f64 columns that the server renders as CSV or JSON, with the ABA
-- recording in the same folder; or 'text', for simulations done before it, the series
-- and spectrum as CSV and JSON files with the recording in `recording/`. Set with the
-- results, in the completion transaction.
CREATE TYPE results_layout AS ENUM ('text', 'columns');
ALTER TABLE simulation ADD COLUMN results_layout results_layout;
UPDATE simulation SET results_layout = 'text' WHERE results_prefix IS NOT NULL;
ALTER TABLE simulation
    ADD CHECK ((results_layout IS NULL) = (results_prefix IS NULL));
