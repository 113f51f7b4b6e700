"""pretrain: select episodes from the catalog (SQL and/or datasets, optionally a weighted mixture), train
ABC-DiT or ABC-VLA from scratch or from pretrained encoders, register its checkpoints. Reruns with the same parameters
resume the same run."""

from __future__ import annotations

from prefect import flow

from abc_core.models.policy import preset as model_preset
from abc_core.train import TrainConfig
from tasks.train import recorded_training_data, run_id_for, run_training, select_training_data


@flow(name="pretrain")
def pretrain(datasets: list[str] | None = None, where: str | None = None, mixture: dict[str, float] | None = None,
             preset: str = "tiny", backbone: str | None = None, conditioning: str | None = None, max_prefix: int = 7,
             vision_weights: str | None = None, text_weights: str | None = None, nproc: int = 1,
             run_name: str | None = None, train: TrainConfig = TrainConfig(), policy: dict | None = None,
             data_of: str | None = None, vlm_weights: str | None = None) -> dict:
    """`preset`: ABC-DiT's (tiny, S, B, L, xL) or ABC-VLA's (vla-tiny, vla-4b, with `vlm_weights`, a local Gemma 3
    folder); `backbone`: vit or resnet, `conditioning`: xattn, adaln or both, ABC-VLA's connector: adaln, xattn or
    xattn-fast (none: the preset's); `train`: the training
    settings (a partial dict is filled from the pretraining recipe); `policy`: other fields of the preset's
    PolicyConfig, e.g. {"time_alpha": 1.5} (a field also given as an argument, such as conditioning, is taken from
    `policy`); `data_of`: a run whose selection (episode windows, prompts, subtasks, as recorded when it started) is
    trained on instead."""
    if data_of and (where or datasets or mixture):
        raise ValueError("data_of replaces the selection: give it without where, datasets or mixture")
    policy = model_preset(preset, backbone, **{"conditioning": conditioning, "max_prefix": max_prefix,
                                               "vision_weights": vision_weights, "text_weights": text_weights,
                                               "vlm_weights": vlm_weights,
                                               **(policy or {})})
    selection = {"where": where, "datasets": datasets} | ({"data_of": data_of} if data_of else {})
    run_id = run_name or run_id_for("pretrain", preset, policy.conditioning, {
        "selection": selection, "mixture": mixture, "policy": policy.to_json(), "train": train.__dict__})
    if data_of:  # its episode windows, in its order, drawn by its mixture
        data = recorded_training_data(data_of)
        mixture = data.pop("mixture")
    else:
        data = select_training_data(where, datasets, mixture)
    return run_training("pretrain", run_id, policy, train, data, mixture=mixture, selection=selection, nproc=nproc)
