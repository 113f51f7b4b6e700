-- DAgger rounds: a policy's rollouts with interventions, the training that followed, sim scores before and after.

CREATE TABLE dagger_rounds (
    round_id           VARCHAR PRIMARY KEY,
    round              INTEGER NOT NULL,        -- 1, 2, ... per task
    task               VARCHAR NOT NULL,
    parent_checkpoint  VARCHAR NOT NULL,
    new_checkpoint     VARCHAR,
    dataset            VARCHAR NOT NULL,        -- the round's episodes in the catalog
    episodes           INTEGER NOT NULL,
    steps              INTEGER NOT NULL,
    intervention_steps INTEGER NOT NULL,
    intervention_ratio DOUBLE NOT NULL,
    mixture            JSON,
    sim_before         DOUBLE,                  -- mean sim progress of the parent on the task
    sim_after          DOUBLE,                  -- and of the new checkpoint
    created_at         TIMESTAMP NOT NULL DEFAULT current_timestamp
);
