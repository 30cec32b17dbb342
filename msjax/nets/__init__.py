"""Learned odometry networks of thesis chapters 4-5 (equinox + optax), DESIGN.md §11.

Modules (one model family each; every model module exports `make` / `loss` / `evaluate`
triples in its `MODELS` dict, the trainer's contract):
- `layers`, `losses`: building blocks and objectives (pose loss, SSIM, balanced BCE, KL, EPE);
  `layers` re-exports the blocks of `base` (conventions, initialisation), `conv` and `dense`;
- `data`: training pairs of the synthetic world (`Pairs`) and TNO visible / LWIR pairs;
- `flow` (FlowNetS, Table 2), `deepvio` (Fig. 51, Tables 2-4), `abstraction` (Fig. 87,
  Table 5), `autoencoder` (5.1, Table 6), `fusion` (FuseNet, 5.2-5.3), `fusion_pose`
  (VoNet, LatentNet, ConvNet on FuseNet, Tables 7-9); the networks of `deepvio` and
  `abstraction` live in `deepvio_model` and `abstraction_model` (re-exported by both);
- `train` (`fit`), `recipes` (the fit recipes of the model modules: DeepVIO's staged training,
  the abstraction model's error elimination, FuseNet's pretraining and latent-space flow),
  `registry` (the nine `msjax train` models, their stages and recipes),
  `checkpoint` (checked `tree_serialise_leaves` files), `command` (the `msjax train`
  sub-command).

Names shared by several modules (`make`, `loss`, `evaluate`, `trainable`, ...) are reached
through their module (`flow.make`); the classes and the unambiguous entry points are also
exported here.
"""

from msjax.nets import (
    abstraction,
    autoencoder,
    checkpoint,
    data,
    deepvio,
    flow,
    fusion,
    fusion_pose,
    layers,
    losses,
    recipes,
    registry,
    train,
)
from msjax.nets.abstraction import AbstractionNet, PoseModel
from msjax.nets.autoencoder import Autoencoder, Odometry, to_odometry
from msjax.nets.checkpoint import Checkpoint
from msjax.nets.data import tno_pairs
from msjax.nets.deepvio import DeepVIO
from msjax.nets.flow import FlowNetS
from msjax.nets.fusion import FuseNet, product_of_gaussians
from msjax.nets.fusion_pose import ConvNet, LatentNet, VoNet
from msjax.nets.layers import MLP, ConvBlock, DeconvBlock, LSTMStack, count_params
from msjax.nets.losses import balanced_bce, endpoint_error, gaussian_kl, pose_loss, ssim
from msjax.nets.pairs import Pairs
from msjax.nets.recipes import eliminate_errors, fit_staged
from msjax.nets.registry import REGISTRY, Recipe
from msjax.nets.train import TrainResult, TrainStatus, fit

__all__ = [
    "MLP",
    "REGISTRY",
    "AbstractionNet",
    "Autoencoder",
    "Checkpoint",
    "ConvBlock",
    "ConvNet",
    "DeconvBlock",
    "DeepVIO",
    "FlowNetS",
    "FuseNet",
    "LSTMStack",
    "LatentNet",
    "Odometry",
    "Pairs",
    "PoseModel",
    "Recipe",
    "TrainResult",
    "TrainStatus",
    "VoNet",
    "abstraction",
    "autoencoder",
    "balanced_bce",
    "checkpoint",
    "count_params",
    "data",
    "deepvio",
    "eliminate_errors",
    "endpoint_error",
    "fit",
    "fit_staged",
    "flow",
    "fusion",
    "fusion_pose",
    "gaussian_kl",
    "layers",
    "losses",
    "pose_loss",
    "product_of_gaussians",
    "recipes",
    "registry",
    "ssim",
    "tno_pairs",
    "to_odometry",
    "train",
]
