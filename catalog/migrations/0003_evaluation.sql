-- Evaluations: trials of a checkpoint on a task, in simulation or on a real robot, and their rubric scores.

CREATE TABLE trials (
    trial_id       VARCHAR PRIMARY KEY,      -- sim/<checkpoint>/<task>/<seed> or real/<checkpoint>/<task>/<n>
    checkpoint_id  VARCHAR NOT NULL,
    task           VARCHAR NOT NULL,
    mode           VARCHAR NOT NULL CHECK (mode IN ('sim', 'real')),
    seed           INTEGER,                  -- sim: the task's seed; real: the trial's number in its queue
    status         VARCHAR NOT NULL CHECK (status IN ('queued', 'scored', 'failed')),
    score          INTEGER,
    max_score      INTEGER NOT NULL,
    progress       DOUBLE,                   -- score / max_score
    strict_success BOOLEAN,                  -- score = max_score
    duration_s     DOUBLE,                   -- sim: time to success or the limit; real: as entered
    time_limit_s   DOUBLE NOT NULL,
    video          VARCHAR,                  -- rollout MP4 (sim, first trials)
    operator       VARCHAR,                  -- real: who ran and scored it
    config         JSON,                     -- runner settings (prefix, horizon, prompt, profile)
    error          VARCHAR,
    queued_at      TIMESTAMP NOT NULL DEFAULT current_timestamp,
    scored_at      TIMESTAMP
);

CREATE TABLE scores (
    trial_id   VARCHAR NOT NULL,
    item       VARCHAR NOT NULL,             -- a rubric item, e.g. "bottle0 in bin"
    points     INTEGER NOT NULL,
    max_points INTEGER NOT NULL,
    PRIMARY KEY (trial_id, item)
);

CREATE VIEW checkpoint_scores AS
    SELECT checkpoint_id, task, mode, count(*) AS trials,
           avg(CAST(strict_success AS DOUBLE)) AS strict_success, avg(progress) AS progress,
           avg(duration_s) AS duration_s
    FROM trials WHERE status = 'scored' GROUP BY checkpoint_id, task, mode;
