-- The paper's task taxonomy, canonical tasks and the log of catalog edits.
--
-- The seven categories are the ABC paper's (appendix): the earlier seven are mapped onto them (handover and
-- articulated tasks to pick-and-place, insertion and assembly to insertion/ejection); `abc data task-map`
-- edits any task's category. A task name as the data spells it stays in `tasks` and on its episodes; `canonical`
-- names the task it is a variant of (itself, by default), and `hours_by_*` count canonical tasks.

DELETE FROM task_categories;
ALTER TABLE task_categories ADD COLUMN title VARCHAR;
INSERT INTO task_categories (name, title, description) VALUES
    ('pick-and-place',      'Pick-and-Place',      'grasp objects and put them somewhere'),
    ('fine-pick-and-place', 'Fine Pick-and-Place', 'small objects or tight placements: millimetre precision'),
    ('folding',             'Folding',             'deformable objects: cloth, paper, bags, boxes'),
    ('insertion-ejection',  'Insertion/Ejection',  'put into or take out of a tight fit: plugs, slots, racks'),
    ('tool-use',            'Tool Use',            'a held tool acts on the scene: sweeping, scooping, pouring'),
    ('sorting',             'Sorting',             'objects grouped by kind into places'),
    ('tying-untying',       'Tying/Untying',       'knots, laces, cables and bags tied or untied');

UPDATE tasks SET category = CASE category
    WHEN 'handover' THEN 'pick-and-place'
    WHEN 'articulated' THEN 'pick-and-place'
    WHEN 'insertion' THEN 'insertion-ejection'
    WHEN 'assembly' THEN 'insertion-ejection'
    ELSE category END;

ALTER TABLE tasks ADD COLUMN canonical VARCHAR;      -- the task this name is a variant of (itself by default)
ALTER TABLE tasks ADD COLUMN name_key VARCHAR;       -- catalog.task_names.task_key(name), filled in by the catalog
ALTER TABLE tasks ADD COLUMN merged_by VARCHAR;      -- 'normaliser', or the user who merged or separated it
ALTER TABLE tasks ADD COLUMN added_at TIMESTAMP;
UPDATE tasks SET canonical = name, added_at = current_timestamp;

-- Every edit of the catalog's data, in order: what, to what, by whom and when (the lineage of a curated dataset).
CREATE SEQUENCE edit_ids START 1;
CREATE TABLE edits (
    edit_id    INTEGER PRIMARY KEY DEFAULT nextval('edit_ids'),
    kind       VARCHAR NOT NULL,                 -- categorize | merge-tasks | separate-task | ...
    target     VARCHAR NOT NULL,                 -- what it changed (a task, a dataset, a selection)
    details    JSON NOT NULL,                    -- the arguments and what was there before
    applied_by VARCHAR NOT NULL,
    applied_at TIMESTAMP NOT NULL DEFAULT current_timestamp
);

CREATE OR REPLACE VIEW usable_episodes AS
    SELECT e.*, coalesce(t.canonical, e.task) AS canonical_task, coalesce(c.category, 'uncategorized') AS category
    FROM episodes e
    LEFT JOIN tasks t ON t.name = e.task
    LEFT JOIN tasks c ON c.name = coalesce(t.canonical, e.task)
    WHERE e.status <> 'failed';

CREATE OR REPLACE VIEW hours_by_task AS
    SELECT canonical_task AS task, category, count(DISTINCT task) AS variants, count(*) AS episodes,
           sum(duration_s) / 3600 AS hours
    FROM usable_episodes GROUP BY canonical_task, category ORDER BY hours DESC, task;

CREATE OR REPLACE VIEW hours_by_category AS
    SELECT category, coalesce(any_value(k.title), category) AS title, count(DISTINCT canonical_task) AS tasks,
           count(*) AS episodes, sum(duration_s) / 3600 AS hours
    FROM usable_episodes LEFT JOIN task_categories k ON k.name = category
    GROUP BY category ORDER BY hours DESC, category;
