-- COCO's `iscrowd` of an imported annotation, kept so the export gives it back. Labelling tools
-- write 1 for every mask they export as RLE (CVAT does), so it does not keep a detection out of
-- matching: a crowd region is matched and chained like any other.
ALTER TABLE detections ADD COLUMN crowd INTEGER NOT NULL DEFAULT 0;
