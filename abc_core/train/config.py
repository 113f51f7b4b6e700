"""The training recipe (`TrainConfig`), declared once, and the recipes of finetuning and DAgger rounds. Plain
dataclasses with no torch behind them, so the CLI and the flows make their options from them cheaply."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass, replace

SCHEDULES = ("constant", "cosine", "linear")

#: what a setting left at none becomes, by model preset: the tiny preset's recipe for a CPU (README: learning),
#: ABC's for the paper's sizes, and ABC-VLA's (its presets, vla-*): ABC's with the gradient's values also clipped
#: The tiny recipe starts with a vision stage (3000 steps, at most a quarter of a run's), on renders of the sim task
#: the demonstrations were recorded in where they say which (placement_task)
PRESET_RECIPES = {
    "tiny": {"lr": 1e-3, "warmup_steps": 100, "schedule": "cosine", "freeze_text": True, "augment_geometry": False,
             "start_weight": 1.0, "grad_clip_value": 0.0, "batch_size": 64, "vision_steps": 3000,
             "placement_renders": 10000, "placement_batch": 32},
    "paper": {"lr": 1e-4, "warmup_steps": 1000, "schedule": "constant", "freeze_text": False,
              "augment_geometry": True, "start_weight": 0.0, "grad_clip_value": 0.0, "batch_size": 32,
              "vision_steps": 0, "placement_renders": 0, "placement_batch": 16},
    "vla": {"lr": 1e-4, "warmup_steps": 1000, "schedule": "constant", "freeze_text": False,
            "augment_geometry": True, "start_weight": 0.0, "grad_clip_value": 100.0, "batch_size": 32,
            "vision_steps": 0, "placement_renders": 0, "placement_batch": 16},
}
#: vision_lr_scale left at none, for an encoder that starts from random weights, by recipe: 1.0 (it has everything
#: to learn); the tiny recipe's vision stage 0.3 of its LR 1e-3 (README: learning)
RANDOM_VISION_LR_SCALE = {"tiny": 0.3, "paper": 1.0, "vla": 1.0}


def recipe_of(preset: str) -> str:
    """Which of PRESET_RECIPES a model preset trains with."""
    return "tiny" if preset == "tiny" else "vla" if preset.startswith("vla-") else "paper"


def by_preset(name: str) -> str:
    return f"; none: the preset's ({', '.join(f'{k} {v[name]}' for k, v in PRESET_RECIPES.items())})"


def setting(default, doc: str):
    """A training setting: its default and a one-line doc, which become the CLI option's help."""
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe, declared once: the `abc train | finetune | dagger` options and the `train` parameter of
    the pretrain, finetune and dagger-round flows are made from these fields. The defaults are pretraining's;
    `FinetuneConfig` and `DaggerConfig` change only what those recipes change."""

    steps: int = setting(2000, "optimizer steps")
    cpu_budget_s: float | None = setting(None, "stop sooner once training used this much CPU time (all threads, "
                                               "counted across resumes)")
    batch_size: int | None = setting(None, "samples per optimizer step, over all ranks and accumulation "
                                           "micro-batches" + by_preset("batch_size"))
    lr: float | None = setting(None, "peak learning rate" + by_preset("lr"))
    warmup_steps: int | None = setting(None, "linear warmup steps" + by_preset("warmup_steps"))
    schedule: str | None = setting(None, "the LR after warmup: constant (ABC's), or a cosine or linear decay to 0 at "
                                         "the end of the steps or of the CPU budget, whichever comes first"
                                   + by_preset("schedule"))
    vision_lr_scale: float | None = setting(None, "the vision encoder's learning rate as a multiple of lr; none: 0.1 "
                                                  "from pretrained weights, from random ones 1.0 (the tiny "
                                                  "recipe's 0.3)")
    freeze_text: bool | None = setting(None, "keep the prompt encoder's weights as they start (random, or CLIP's); "
                                             "its embeddings are then computed once per distinct prompt"
                                       + by_preset("freeze_text"))
    weight_decay: float = setting(0.01, "AdamW weight decay (not on biases and norms)")
    betas: tuple[float, float] = setting((0.9, 0.95), "AdamW betas")
    grad_clip: float = setting(10.0, "gradient-norm clip")
    grad_clip_value: float | None = setting(None, "clip each gradient value to ± this first; 0: not"
                                            + by_preset("grad_clip_value"))
    ema_decay: float | None = setting(0.999, "decay of the weights' moving average, which evaluation, serving and "
                                             "finetuning use (warmed up as min(decay, (1+n)/(10+n))); none: no EMA")
    accumulate: int = setting(1, "micro-batches per optimizer step")
    precision: str = setting("auto", "auto: bf16 autocast on a CUDA device that supports it, a ResNet's "
                                     "convolutions alone in bf16 on a CPU with AMX-BF16, else fp32; bf16; fp32")
    compile: bool = setting(False, "torch.compile the policy")
    eval_every: int | None = setting(100, "steps between offline evaluations (val loss, val action error), and one "
                                          "at the end; none: only at the end")
    checkpoint_every: int | None = setting(500, "steps between checkpoints, and one at the end; none: only at the end")
    keep_best: int = setting(3, "checkpoints kept by val action error (the newest is always kept, for resume)")
    val_batches: int = setting(4, "batches per offline evaluation")
    log_every: int = setting(10, "steps between train-loss logs")
    loader_workers: int = setting(0, "DataLoader worker processes per rank")
    frame_memory_gb: float = setting(4.0, "decode each episode once and keep its frames (at the model's image size) "
                                          "when a dataset's selection fits in this many GB per process; 0: decode "
                                          "the frames of every sample")
    threads: int | None = setting(None, "torch threads per rank; none: the rank's share of the cores, less one "
                                        "per loader worker (each decodes on a core of its own)")
    vision_steps: int | None = setting(None, "a vision stage first: this many steps train the vision encoder alone, "
                                             "to regress the recorded environment state (needs aux_state_weight and "
                                             "adaln or estimate conditioning); then it is frozen, its features are "
                                             "computed once per frame and the rest of the run trains the policy on "
                                             "them, without decoding an image; 0: one stage, all trained together"
                                       + by_preset("vision_steps") + ", at most a quarter of the steps")
    placement_renders: int | None = setting(None, "with a vision stage: this many first frames of placement_task "
                                                  "rendered at placements no demonstration or trial uses, with the "
                                                  "objects' poses as targets, are mixed into its batches (rendered "
                                                  "before the stage, their CPU time counted in the budget); 0: none"
                                            + by_preset("placement_renders") + ", where there is a placement_task, "
                                                                               "and at most the stage's draws")
    placement_task: str | None = setting(None, "the sim task the data was recorded from, as sim-eval names it "
                                               "(bottles:bottles=1), for placement_renders; none: the one a "
                                               "pretraining run's demonstrations say they were recorded in, if any")
    placement_batch: int | None = setting(None, "placement renders added to each vision-stage batch; with the "
                                                "policy's environment_at start, the whole batch (the demonstrations' "
                                                "later frames no longer show where the objects started)"
                                          + by_preset("placement_batch"))
    freeze_vision: bool | None = setting(None, "train the policy on the frozen vision encoder's features from the "
                                               "first step (adaln conditioning); none: frozen when continuing a "
                                               "policy whose encoder a vision stage froze, else trained")
    augment: bool = setting(True, "ABC's image augmentations: colour jitter on every view, and the top view's "
                                  "rotation and crop where augment_geometry says")
    augment_geometry: bool | None = setting(None, "rotate and crop the top view (ABC's, for real cameras that are "
                                                  "never placed twice alike)" + by_preset("augment_geometry"))
    keyframe_weight: float = setting(0.0, "draw samples where the motion starts, stops, turns or a gripper acts "
                                          "more often: each in proportion to 1 + this × its keyframe score (the "
                                          "change between the actions before and after it) over the mean; 0: "
                                          "uniform")
    start_weight: float | None = setting(None, "draw the first start_steps of every episode more often: in "
                                               "proportion to 1 + this over their share of the data (1: about half "
                                               "the samples come from there in 280-step episodes); where the arms "
                                               "still rest at home only the images say where to go; 0: no extra "
                                               "weight" + by_preset("start_weight"))
    start_steps: int = setting(40, "how many of each episode's first steps start_weight draws more often")
    seed: int = setting(0, "seed of the data order and every random draw")
    device: str = setting("auto", "auto (CUDA when available), cpu, cuda, cuda:N")

    def __post_init__(self):
        for name in ("steps", "batch_size", "accumulate", "eval_every", "checkpoint_every", "keep_best",
                     "val_batches", "log_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name} {getattr(self, name)}: expected >= 1")
        if self.cpu_budget_s is not None and self.cpu_budget_s <= 0:
            raise ValueError(f"cpu_budget_s {self.cpu_budget_s}: expected a positive number of seconds")
        if self.schedule is not None and self.schedule not in SCHEDULES:
            raise ValueError(f"schedule {self.schedule!r}: expected one of {', '.join(SCHEDULES)}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision {self.precision!r}: expected auto, bf16 or fp32")
        if self.loader_workers < 0 or (self.warmup_steps or 0) < 0:
            raise ValueError("loader_workers and warmup_steps must be >= 0")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"ema_decay {self.ema_decay}: expected between 0 and 1 (or none)")
        if self.keyframe_weight < 0 or (self.start_weight or 0) < 0:
            raise ValueError(f"keyframe_weight {self.keyframe_weight}, start_weight {self.start_weight}: expected "
                             ">= 0")
        if (self.vision_steps or 0) < 0:
            raise ValueError(f"vision_steps {self.vision_steps}: expected >= 0")
        if self.vision_steps and self.freeze_vision:
            raise ValueError(f"vision_steps {self.vision_steps} with freeze_vision: a vision stage trains the encoder "
                             "that freeze_vision keeps frozen")
        if (self.placement_renders or 0) < 0 or (self.placement_batch or 1) < 1:
            raise ValueError(f"placement_renders {self.placement_renders}, placement_batch {self.placement_batch}: "
                             "expected >= 0 and >= 1")
        if self.placement_renders and not (self.vision_steps and self.placement_task):
            raise ValueError(f"placement_renders {self.placement_renders}: they feed a vision stage, which needs "
                             f"vision_steps (here {self.vision_steps}) and placement_task (here "
                             f"{self.placement_task!r}, the sim task the data was recorded from)")
        if self.start_steps < 1:
            raise ValueError(f"start_steps {self.start_steps}: expected >= 1")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads {self.threads}: expected >= 1")
        object.__setattr__(self, "betas", tuple(self.betas))  # JSON and Prefect hand it over as a list

    def for_preset(self, preset: str, vision_stage: bool = True) -> TrainConfig:
        """This config with what it leaves at none taken from the model preset's recipe. The recipe's vision stage
        takes at most a quarter of the steps, where the policy can have one (`vision_stage`: an ABC-DiT head that
        reads the camera summaries, with an environment-state loss); its placement renders need a placement_task,
        and are no more than the stage's batches draw."""
        filled = {k: v for k, v in PRESET_RECIPES[recipe_of(preset)].items() if getattr(self, k) is None}
        if "vision_steps" in filled:
            filled["vision_steps"] = min(filled["vision_steps"], self.steps // 4) if vision_stage else 0
        stage = filled.get("vision_steps", self.vision_steps)
        if "placement_renders" in filled:  # where there is a task to render, no more than the stage's batches draw
            draws = stage * filled.get("placement_batch", self.placement_batch) if self.placement_task else 0
            filled["placement_renders"] = min(filled["placement_renders"], draws)
        return replace(self, **filled)


def recipe(name: str, base: type[TrainConfig] = TrainConfig, **defaults) -> type[TrainConfig]:
    """A TrainConfig with other defaults, as a class of its own: a flow parameter typed with it fills what a run
    leaves out from the recipe, not from pretraining. Fields keep their types and docs."""
    known = {f.name: f for f in fields(base)}
    unknown = set(defaults) - set(known)
    if unknown:
        raise TypeError(f"recipe {name}: no such settings {sorted(unknown)}")
    changed = [(k, known[k].type, field(default=v, metadata=known[k].metadata)) for k, v in defaults.items()]
    cls = make_dataclass(name, changed, bases=(base,), frozen=True)
    cls.__module__ = __name__
    cls.__doc__ = f"{base.__name__} with the {name.removesuffix('Config').lower()} recipe's defaults: {defaults}"
    return cls


#: the released finetune: the pretraining recipe at LR 1e-5, on the parent's vision encoder (no vision stage)
FinetuneConfig = recipe("FinetuneConfig", steps=1000, lr=1e-5, vision_steps=0, placement_renders=0)
#: a DAgger round: a short continuation on the round's mixture (no vision stage), one checkpoint, kept; its draws
#: follow the mixture alone (no extra weight on the first steps of each window)
DaggerConfig = recipe("DaggerConfig", steps=200, batch_size=8, lr=1e-5, warmup_steps=10, eval_every=None,
                      checkpoint_every=None, keep_best=1, start_weight=0.0, vision_steps=0, placement_renders=0)
