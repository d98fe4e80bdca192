-- Whether a pair was matched knowing where it lies: under the placement's prediction (so a
-- failed plain match was tried again guided and described from the other's view), or asked for
-- by the closure, which predicted it. A pair that failed without one is tried once more when the
-- closure comes to predict it. Rows from before start at 0: each failure may be retried once.
ALTER TABLE overlaps ADD COLUMN predicted INTEGER NOT NULL DEFAULT 0;
