-- Non-destructive dataset editing: dropped episodes, cut step ranges (trims: the cache is not rewritten), the
-- datasets' frame rate (a merge needs one), and what each training run selected, as it was (reproducible after
-- later edits). Every edit is also a row of `edits`.

ALTER TABLE episodes ADD COLUMN dropped BOOLEAN DEFAULT false;
ALTER TABLE episodes ADD COLUMN drop_reason VARCHAR;
ALTER TABLE episodes ADD COLUMN ingested_as VARCHAR;   -- the dataset it was ingested into (a split moves it on)
UPDATE episodes SET dropped = false, ingested_as = dataset;

ALTER TABLE datasets ADD COLUMN fps DOUBLE DEFAULT 30;
UPDATE datasets SET fps = 30;

-- Steps [start_step, end_step) of an episode that training does not see (idle heads and tails, bad stretches).
CREATE TABLE episode_cuts (
    dataset    VARCHAR NOT NULL,
    episode_id VARCHAR NOT NULL,
    start_step INTEGER NOT NULL,
    end_step   INTEGER NOT NULL,               -- exclusive
    PRIMARY KEY (dataset, episode_id, start_step)
);

-- The episode windows a training run drew from, with the labels it saw.
CREATE TABLE run_episodes (
    run_id      VARCHAR NOT NULL,
    ordinal     INTEGER NOT NULL,              -- its place in the run's list (the order the sampler indexes)
    split       VARCHAR NOT NULL,              -- train | val
    dataset     VARCHAR NOT NULL,
    episode_id  VARCHAR NOT NULL,
    cache_uri   VARCHAR NOT NULL,
    num_steps   INTEGER NOT NULL,
    start_step  INTEGER NOT NULL,
    stop_step   INTEGER,
    prompt      VARCHAR,
    operator_id VARCHAR,
    subtasks    JSON,
    part        VARCHAR
);

-- Usable: not failed, not dropped. `duration_s` is what is left after cuts (`source_duration_s` the whole).
CREATE OR REPLACE VIEW usable_episodes AS
    WITH cut AS (
        SELECT dataset, episode_id, sum(end_step - start_step) AS cut_steps FROM episode_cuts GROUP BY ALL)
    SELECT e.* REPLACE (CASE WHEN x.cut_steps IS NULL THEN e.duration_s
                             ELSE e.duration_s * (e.num_steps - x.cut_steps) / e.num_steps END AS duration_s),
           e.duration_s AS source_duration_s, e.num_steps - coalesce(x.cut_steps, 0) AS kept_steps,
           coalesce(t.canonical, e.task) AS canonical_task, coalesce(c.category, 'uncategorized') AS category
    FROM episodes e
    LEFT JOIN cut x ON x.dataset = e.dataset AND x.episode_id = e.episode_id
    LEFT JOIN tasks t ON t.name = e.task
    LEFT JOIN tasks c ON c.name = coalesce(t.canonical, e.task)
    WHERE e.status <> 'failed' AND NOT e.dropped;

-- Subtask segments with the steps of them that cuts leave.
CREATE VIEW kept_subtasks AS
    SELECT s.dataset, s.episode_id, s.start_step, s.end_step, s.label,
           s.end_step - s.start_step - coalesce(sum(greatest(0, least(s.end_step, c.end_step)
                                                          - greatest(s.start_step, c.start_step)))
                                                FILTER (WHERE c.start_step IS NOT NULL), 0) AS kept_steps
    FROM subtasks s
    LEFT JOIN episode_cuts c ON c.dataset = s.dataset AND c.episode_id = s.episode_id
    GROUP BY s.dataset, s.episode_id, s.start_step, s.end_step, s.label;

CREATE OR REPLACE VIEW annotated_hours AS
    WITH per_episode AS (
        SELECT e.dataset, e.episode_id, e.canonical_task AS task, e.duration_s,
               count(s.label) FILTER (s.kept_steps > 0) AS n_subtasks,
               coalesce(sum(s.kept_steps * e.source_duration_s / e.num_steps), 0) AS covered_s
        FROM usable_episodes e
        LEFT JOIN kept_subtasks s ON s.dataset = e.dataset AND s.episode_id = e.episode_id
        GROUP BY ALL
    )
    SELECT task, count(*) AS episodes, count(*) FILTER (n_subtasks > 0) AS annotated_episodes,
           sum(duration_s) / 3600 AS hours,
           coalesce(sum(duration_s) FILTER (n_subtasks > 0), 0) / 3600 AS annotated_hours,
           sum(covered_s) / 3600 AS subtask_hours
    FROM per_episode GROUP BY task ORDER BY hours DESC, task;

CREATE OR REPLACE VIEW task_variants AS
    SELECT t.canonical, c.category, t.name AS variant, t.merged_by, count(e.episode_id) AS episodes,
           coalesce(sum(e.duration_s), 0) / 3600 AS hours
    FROM tasks t
    LEFT JOIN tasks c ON c.name = t.canonical
    LEFT JOIN usable_episodes e ON e.task = t.name
    GROUP BY ALL ORDER BY t.canonical, episodes DESC, variant;
