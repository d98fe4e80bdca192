-- Detections made by the bundled (or a registered) model: which model version made each, its
-- widest point, its simplified outline, and the photo's scale when a ruler gives one.
ALTER TABLE detections ADD COLUMN model TEXT;
ALTER TABLE detections ADD COLUMN width_px REAL;
ALTER TABLE detections ADD COLUMN polygons TEXT;
ALTER TABLE detections ADD COLUMN mm_per_px REAL;
