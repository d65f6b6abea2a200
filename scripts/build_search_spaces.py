"""Write manifests/search_spaces.json: the study's search spaces (its Tables 9-10) as data.

Usage: python scripts/build_search_spaces.py

Transcribed by hand from manifests/reference/search_spaces.md (the paper's tables, shipped with
the project); this script reads no file. Parameter names are the snake_case names
the training tables map onto d3rlpy (and the chunked-policy) configs. `tests/test_search_spaces.py`
checks this file against the reference tables, row by row.
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lu(name, low, high, label):
    return {"name": name, "dist": "loguniform", "low": low, "high": high, "label": label}


def u(name, low, high, label):
    return {"name": name, "dist": "uniform", "low": low, "high": high, "label": label}


def i(name, low, high, label):
    return {"name": name, "dist": "int", "low": low, "high": high, "label": label}


def c(name, choices, label):
    return {"name": name, "dist": "categorical", "choices": choices, "label": label}


LR = (1e-5, 1e-2)
GAMMA = lu("gamma", 0.9, 0.999, "discount gamma")
TAU = u("tau", 0.001, 0.02, "target tau")
CRITICS = i("n_critics", 1, 4, "critics")
CLIP = u("grad_clip", 0.1, 2.0, "gradient clip")

BC = [lu("learning_rate", *LR, "learning rate"), lu("weight_decay", 1e-4, 1e-1, "weight decay"),
      CLIP, u("dropout", 0.0, 0.3, "dropout"), c("hidden_units", [128, 256, 512], "hidden units")]
DT = [lu("learning_rate", *LR, "learning rate"), lu("weight_decay", 1e-4, 1e-1, "weight decay"),
      CLIP, c("context_size", [10, 20, 30], "context size"),
      c("hidden_units", [128, 256], "hidden units"), u("dropout", 0.0, 0.3, "dropout"),
      c("num_heads", [1, 2, 4], "attention heads"), i("num_layers", 2, 5, "layers"), GAMMA,
      c("reward_scale", [0, 1], "reward scale")]
PERCENTILE = u("train_percentile", 0.0, 90.0, "train percentile")
CHUNK_WD = lu("weight_decay", 1e-6, 1e-2, "weight decay")

CONTINUOUS = {
    "bc": BC + [c("policy_type", ["deterministic", "stochastic"], "policy type")],
    "bcp": BC + [c("policy_type", ["deterministic", "stochastic"], "policy type"), PERCENTILE],
    "bcq": [lu("actor_learning_rate", *LR, "actor LR"), lu("critic_learning_rate", *LR, "critic LR"),
            lu("imitator_learning_rate", *LR, "imitator LR"), GAMMA, TAU, CRITICS,
            i("update_actor_interval", 1, 4, "actor-update interval"), u("lam", 0.5, 0.95, "lambda"),
            i("n_action_samples", 20, 200, "action samples"), i("rl_start_step", 0, 10000, "RL start step"),
            u("beta", 0.1, 0.9, "beta")],
    "cql": [lu("actor_learning_rate", *LR, "actor LR"), lu("critic_learning_rate", *LR, "critic LR"),
            lu("temp_learning_rate", *LR, "temperature LR"), lu("alpha_learning_rate", *LR, "alpha LR"),
            GAMMA, TAU, u("conservative_weight", 0.1, 10.0, "conservative weight"),
            u("alpha_threshold", -1.0, 20.0, "alpha threshold"),
            i("n_action_samples", 5, 20, "action samples"), CRITICS],
    "dt": DT,
    "iql": [lu("actor_learning_rate", *LR, "actor LR"), lu("critic_learning_rate", *LR, "critic LR"),
            GAMMA, TAU, CRITICS, u("expectile", 0.5, 0.9, "expectile"),
            u("weight_temp", 1.0, 10.0, "weight temperature")],
    "rebrac": [lu("actor_learning_rate", *LR, "actor LR"), lu("critic_learning_rate", *LR, "critic LR"),
               lu("actor_beta", 1e-5, 1.0, "actor beta"), lu("critic_beta", 1e-5, 1.0, "critic beta"),
               GAMMA, TAU, CRITICS, u("target_smoothing_sigma", 0.0, 0.5, "smoothing sigma"),
               u("target_smoothing_clip", 0.0, 1.0, "smoothing clip")],
    "act": [lu("learning_rate", *LR, "learning rate"), lu("kl_weight", 1.0, 10.0, "KL weight"),
            c("chunk_size", [2, 8], "action chunk size"), c("action_horizon", [1, 4], "action horizon"),
            CHUNK_WD, CLIP],
    "vqbet": [lu("learning_rate", *LR, "learning rate"), lu("offset_learning_rate", *LR, "offset LR"),
              c("chunk_size", [2, 8], "action chunk size"), c("action_horizon", [1, 4], "action horizon"),
              u("vqvae_step_ratio", 0.1, 0.4, "VQ-VAE step ratio"),
              lu("commitment_weight", 0.01, 1.0, "commitment weight"),
              u("focal_gamma", 0.5, 5.0, "focal gamma"), u("offset_loss_weight", 0.1, 5.0, "offset-loss weight"),
              u("primary_code_weight", 1.0, 10.0, "primary-code weight"),
              u("secondary_code_weight", 0.1, 3.0, "secondary-code weight"), CHUNK_WD, CLIP],
    "diffusion": [lu("learning_rate", 1e-5, 1e-3, "learning rate"),
                  c("diffusion_steps", [50, 100], "diffusion steps"),
                  i("inference_steps", 20, 100, "inference steps"),
                  c("chunk_size", [8, 16], "action chunk size"), c("action_horizon", [1, 4], "action horizon"),
                  CHUNK_WD, CLIP],
}
DISCRETE_BC = BC + [u("regularization", 0.0, 1.0, "regularization")]
DISCRETE = {
    "bc": DISCRETE_BC,
    "bcp": DISCRETE_BC + [PERCENTILE],
    "bcq": [lu("learning_rate", *LR, "learning rate"), GAMMA, CRITICS,
            i("target_update_interval", 2000, 20000, "target interval"),
            u("action_flexibility", 0.01, 0.1, "action flexibility"), u("beta", 0.1, 0.9, "beta")],
    "cql": [lu("learning_rate", *LR, "learning rate"), GAMMA, CRITICS,
            i("target_update_interval", 1000, 10000, "target interval"), u("alpha", 0.1, 2.0, "alpha")],
    "dt": DT,
}
BUDGETS = {
    "continuous": {"bcq": {"gradient_steps": 500_000}, "cql": {"gradient_steps": 500_000},
                   "iql": {"gradient_steps": 500_000}, "rebrac": {"gradient_steps": 500_000},
                   "bc": {"epochs": 50}, "bcp": {"epochs": 50}, "dt": {"epochs": 50},
                   "act": {"epochs": 100}, "diffusion": {"epochs": 100}, "vqbet": {"epochs": 300}},
    "discrete": {"bcq": {"gradient_steps": 250_000}, "cql": {"gradient_steps": 250_000},
                 "bc": {"epochs": 50}, "bcp": {"epochs": 50}, "dt": {"epochs": 50}},
}
NOTES = {
    "hidden_units": "width of each hidden layer; BC/BCP use 2 layers, DT 3",
    "evaluation": "final checkpoint, 100 episodes",
    "strong_baseline": "95th-percentile configuration retrained over 5 seeds",
    "dataset_score": "mean normalized score of the top 25% of trials",
}


def main() -> None:
    doc = {"schema_version": 1, "source": "JumpStart paper, Tables 9-10",
           "budgets": BUDGETS, "notes": NOTES,
           "spaces": {"continuous": CONTINUOUS, "discrete": DISCRETE}}
    out = ROOT / "manifests" / "search_spaces.json"
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
