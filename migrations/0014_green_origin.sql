-- Where a simulation's Green's functions came from (worker::green): computed for it, a
-- worker's disk cache, or the store the workers share. /metrics counts them.
ALTER TABLE simulation ADD COLUMN green_origin text
    CHECK (green_origin IN ('computed', 'local', 'shared'));
