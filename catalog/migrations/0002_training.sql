-- Training runs, their checkpoints (with lineage) and their offline metrics.

CREATE TABLE runs (
    run_id     VARCHAR PRIMARY KEY,
    kind       VARCHAR NOT NULL,             -- pretrain | finetune | dagger
    parent     VARCHAR,                      -- the checkpoint a finetune or DAgger round starts from
    config     JSON NOT NULL,                -- model and training configuration
    selection  JSON,                         -- the data: SQL selection or mixture weights, episode counts
    run_dir    VARCHAR NOT NULL,
    status     VARCHAR NOT NULL CHECK (status IN ('running', 'finished', 'failed')),
    started_at TIMESTAMP NOT NULL DEFAULT current_timestamp,
    updated_at TIMESTAMP NOT NULL DEFAULT current_timestamp
);

CREATE TABLE checkpoints (
    checkpoint_id VARCHAR PRIMARY KEY,       -- <run_id>/step_<step>
    run_id        VARCHAR NOT NULL,
    parent        VARCHAR,                   -- the checkpoint this run started from (lineage)
    step          INTEGER NOT NULL,
    preset        VARCHAR NOT NULL,
    conditioning  VARCHAR NOT NULL,
    mixture       JSON,
    metrics       JSON,                      -- train_loss, val_loss, val_action_error at this step
    path          VARCHAR,                   -- NULL once pruned (not among the best k)
    created_at    TIMESTAMP NOT NULL DEFAULT current_timestamp
);

CREATE TABLE train_metrics (
    run_id VARCHAR NOT NULL,
    step   INTEGER NOT NULL,
    name   VARCHAR NOT NULL,                 -- train_loss | val_loss | val_action_error | lr | ...
    value  DOUBLE NOT NULL,
    PRIMARY KEY (run_id, step, name)
);

CREATE VIEW checkpoint_lineage AS
    WITH RECURSIVE lineage(checkpoint_id, ancestor, depth) AS (
        SELECT checkpoint_id, parent, 1 FROM checkpoints WHERE parent IS NOT NULL
        UNION ALL
        SELECT l.checkpoint_id, c.parent, l.depth + 1
        FROM lineage l JOIN checkpoints c ON c.checkpoint_id = l.ancestor
        WHERE c.parent IS NOT NULL
    )
    SELECT * FROM lineage;
