-- Who collected a recording, as the uploader named it (`?operator=`): the episodes of its
-- ingest take it where the recording names no operator of its own, else the token's name
-- (docs/CURATION.md, "Who collected what"). NULL for uploads made before this column.
ALTER TABLE uploads ADD COLUMN operator TEXT;
