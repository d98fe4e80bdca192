-- Idempotency-Key: a POST retried with the same key (by the same API key) gets the first
-- answer again. A row with no status is a request still running (or abandoned by a crash:
-- it is taken over once older than the request deadline).
CREATE TABLE idempotency (
    key_id       INTEGER NOT NULL,
    key          TEXT    NOT NULL,
    request_hash TEXT    NOT NULL,
    status       INTEGER,
    content_type TEXT,
    body         BLOB,
    created_at   INTEGER NOT NULL,
    PRIMARY KEY (key_id, key)
);
CREATE INDEX idempotency_created ON idempotency(created_at);
