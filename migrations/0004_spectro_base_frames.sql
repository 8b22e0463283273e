-- Frames per row of spectrogram level 0 (crates/bundle layout), per channel: the
-- pyramid now starts finer (2 frames per row instead of 16) so that fine-zoom tiles
-- are read, not computed; trips ingested before keep their 16 and render as before.
ALTER TABLE trip_channel ADD COLUMN spectro_base_frames integer NOT NULL DEFAULT 16
    CHECK (spectro_base_frames > 0 AND (spectro_base_frames & (spectro_base_frames - 1)) = 0);
ALTER TABLE trip_channel ALTER COLUMN spectro_base_frames DROP DEFAULT;
