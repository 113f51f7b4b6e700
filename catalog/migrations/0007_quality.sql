-- Quality checks per episode (abc_core.data.quality, run by `abc data check` and by prepare-data), and a view
-- of every usable episode with its flags, the duration against its task's included.

CREATE TABLE episode_quality (
    dataset         VARCHAR NOT NULL,
    episode_id      VARCHAR NOT NULL,
    frozen_steps    INTEGER NOT NULL,          -- longest repeat of a camera's frame while an arm moved
    frozen_camera   VARCHAR,
    out_of_range    INTEGER NOT NULL,          -- state values beyond the joint limits
    max_joint_speed DOUBLE NOT NULL,           -- rad/s
    speed_spikes    INTEGER NOT NULL,          -- steps faster than the spike threshold
    gripper_min     DOUBLE NOT NULL,
    gripper_max     DOUBLE NOT NULL,
    idle_fraction   DOUBLE NOT NULL,           -- share of steps in the idle head and tail
    flags           VARCHAR[] NOT NULL,        -- the checks above that crossed their thresholds
    checked_at      TIMESTAMP NOT NULL DEFAULT current_timestamp,
    PRIMARY KEY (dataset, episode_id)
);

-- The duration check: a robust z-score (median, MAD) within the episode's canonical task, once it has 5 episodes.
CREATE VIEW episode_flags AS
    WITH spread AS (
        SELECT canonical_task, median(duration_s) AS med, count(*) AS n FROM usable_episodes GROUP BY ALL),
    mad AS (
        SELECT u.canonical_task, median(abs(u.duration_s - s.med)) * 1.4826 AS mad
        FROM usable_episodes u JOIN spread s ON s.canonical_task IS NOT DISTINCT FROM u.canonical_task
        GROUP BY ALL),
    scored AS (
        SELECT u.dataset, u.episode_id, u.canonical_task, u.operator_id, u.duration_s,
               CASE WHEN s.n >= 5 AND m.mad > 0 THEN (u.duration_s - s.med) / m.mad END AS duration_z,
               q.* EXCLUDE (dataset, episode_id, flags), q.flags AS check_flags
        FROM usable_episodes u
        JOIN spread s ON s.canonical_task IS NOT DISTINCT FROM u.canonical_task
        JOIN mad m ON m.canonical_task IS NOT DISTINCT FROM u.canonical_task
        LEFT JOIN episode_quality q ON q.dataset = u.dataset AND q.episode_id = u.episode_id)
    SELECT * EXCLUDE (check_flags),
           list_concat(coalesce(check_flags, []::VARCHAR[]),
                       CASE WHEN abs(duration_z) > 3.5 THEN ['duration'] ELSE []::VARCHAR[] END) AS flags,
           checked_at IS NOT NULL AS checked
    FROM scored;

-- The operator and subtask vocabularies of each dataset (a checkpoint keeps those it was trained on).
CREATE VIEW label_maps AS
    SELECT dataset, 'operator' AS kind, operator_id AS label, count(*) AS episodes, sum(kept_steps) AS steps
    FROM usable_episodes WHERE operator_id IS NOT NULL GROUP BY ALL
    UNION ALL
    SELECT s.dataset, 'subtask', s.label, count(DISTINCT s.episode_id), sum(s.kept_steps)
    FROM kept_subtasks s JOIN usable_episodes u USING (dataset, episode_id) WHERE s.kept_steps > 0 GROUP BY ALL
    ORDER BY dataset, kind, label;
