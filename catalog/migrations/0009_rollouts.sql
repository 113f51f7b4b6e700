-- A real trial run through the deployment loop (`abc real-eval run`) keeps its recorded rollout: the episode folder
-- in the recorder format, with the commands sent and each step's time.

ALTER TABLE trials ADD COLUMN rollout VARCHAR;
