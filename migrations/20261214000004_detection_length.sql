-- A detection's length (thin regions: cracks) is measured once, when it is stored, instead of
-- decoding its mask on every read.
ALTER TABLE detections ADD COLUMN length_px REAL NOT NULL DEFAULT 0;
