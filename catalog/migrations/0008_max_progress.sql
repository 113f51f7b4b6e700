-- ABC's evaluation summary: a trial's best progress at any step (its final progress can be lower, e.g. a bottle
-- that bounced back out of the bin), and per checkpoint and task the mean reward (score) and mean max progress.
-- A real trial is scored once, at its end, so its max progress is its progress.

ALTER TABLE trials ADD COLUMN max_progress DOUBLE;

CREATE OR REPLACE VIEW checkpoint_scores AS
    SELECT checkpoint_id, task, mode, count(*) AS trials,
           avg(CAST(strict_success AS DOUBLE)) AS strict_success, avg(progress) AS progress,
           avg(duration_s) AS duration_s, count(*) FILTER (WHERE strict_success) AS successes,
           avg(score) AS mean_reward, avg(coalesce(max_progress, progress)) AS max_progress
    FROM trials WHERE status = 'scored' GROUP BY checkpoint_id, task, mode;
