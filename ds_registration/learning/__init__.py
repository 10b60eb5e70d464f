"""Learning: the resumable unsupervised training loop of the feature network. Builds on :mod:`ds_registration.matching`."""

from ds_registration.learning.training import (FolderRun, TrainSettings, load_train_settings, model_from_checkpoint, train,
                                               train_folder)

__all__ = ["FolderRun", "TrainSettings", "load_train_settings", "model_from_checkpoint", "train", "train_folder"]
