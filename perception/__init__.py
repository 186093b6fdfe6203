"""Perception: the TCN tactile classifier, its data loaders and its Drake LeafSystem.

- `perception.data`: published-format folders (`load_folder`, `load_folders`, `write_folder`,
  `load_series_file`) with the repair/reject policy in its docstring.
- `perception.tcn`: `TcnConfig`, `Tcn` ((N, T, 3) -> (N, 7) logits), `LastStepTcn` (exact,
  faster inference of the last-step logits), `LastStepEnsemble` (the same for K stacked TCNs).
- `perception.model`: `load_model(model_dir=None) -> Classifier` with `predict(batch)` (one TCN
  or an ensemble: mean of the members' softmax probabilities).
- `perception.train`, `perception.cv` (stratified k-fold cross-validation of a training
  recipe), `perception.pseudo` (self-training on unlabelled series: teacher pseudo-labels,
  student), `perception.evaluate`, `perception.export` (p(z|s) file).
- `perception.system`: `PerceptionSystem`, the once-per-stroke LeafSystem.
"""
