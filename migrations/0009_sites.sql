-- Defect sites (docs/detection.md section 10, crates/db/src/sites.rs): detections of all
-- trips clustered per line, rail and position; every processed trip's passes over them;
-- engineers' verdicts.

CREATE TABLE defect_site (
    id                  bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    line                text NOT NULL,
    rail                text NOT NULL CHECK (rail IN ('left', 'right')),
    -- SI inside: the mean chainage of its detections, m.
    chainage_m          double precision NOT NULL,
    track               text,
    lat_deg             double precision,
    lon_deg             double precision,
    -- The kind most of its detections were called.
    kind                text NOT NULL CHECK (kind IN ('squat', 'insulated_joint', 'weld')),
    -- Of a squat: from its latest estimated size (bundle::Severity::of_squat).
    severity            text CHECK (severity IN ('light', 'moderate', 'severe')),
    depth_m             double precision,
    depth_ln_sd         double precision,
    length_m            double precision,
    length_ln_sd        double precision,
    -- recorded_at (else created_at) of the first and last trips that detected it.
    first_seen          timestamptz,
    last_seen           timestamptz,
    passes_detected     integer NOT NULL DEFAULT 0,
    passes_over         integer NOT NULL DEFAULT 0,
    peak_aba_max_m_per_s2 double precision,
    verdict             text CHECK (verdict IN ('confirmed', 'rejected')),
    verdict_comment     text,
    verdict_at          timestamptz,
    created_at          timestamptz NOT NULL DEFAULT now(),
    updated_at          timestamptz NOT NULL DEFAULT now()
);
-- The squat map reads a line's sites in this order, without a sort.
CREATE INDEX defect_site_place_idx ON defect_site (line, chainage_m, id);

-- Where a processed trip ran, per line: its passes over every site in the range.
CREATE TABLE trip_extent (
    trip_id      bigint NOT NULL REFERENCES trip (id) ON DELETE CASCADE,
    line         text NOT NULL,
    from_m       double precision NOT NULL,
    to_m         double precision NOT NULL CHECK (to_m >= from_m),
    PRIMARY KEY (trip_id, line)
);
CREATE INDEX trip_extent_line_idx ON trip_extent (line, from_m, to_m);

-- One processed trip over one site, detected or not (the growth trend: peak per pass).
CREATE TABLE site_pass (
    site_id      bigint NOT NULL REFERENCES defect_site (id) ON DELETE CASCADE,
    trip_id      bigint NOT NULL REFERENCES trip (id) ON DELETE CASCADE,
    seen_at      timestamptz NOT NULL,
    detections   integer NOT NULL CHECK (detections >= 0),
    peak_aba_m_per_s2 double precision,
    PRIMARY KEY (site_id, trip_id)
);
CREATE INDEX site_pass_trip_idx ON site_pass (trip_id);

ALTER TABLE trip_detection
    ADD COLUMN site_id bigint REFERENCES defect_site (id) ON DELETE SET NULL,
    ADD COLUMN lat_deg double precision,
    ADD COLUMN lon_deg double precision,
    -- A squat's estimated size and the σ of its logarithm.
    ADD COLUMN depth_m double precision,
    ADD COLUMN depth_ln_sd double precision,
    ADD COLUMN length_m double precision,
    ADD COLUMN length_ln_sd double precision;
CREATE INDEX trip_detection_site_idx ON trip_detection (site_id);

-- Whether a line is known (the squat map of an unknown line is a 404).
CREATE INDEX trip_position_line_idx ON trip_position (line);
