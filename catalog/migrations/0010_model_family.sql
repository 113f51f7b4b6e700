-- Which policy family a checkpoint is: dit (ABC-DiT) or vla (ABC-VLA). Checkpoints from before are ABC-DiT's.

ALTER TABLE checkpoints ADD COLUMN family VARCHAR DEFAULT 'dit';
UPDATE checkpoints SET family = 'dit' WHERE family IS NULL;
