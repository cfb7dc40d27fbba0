"""Method II with a learned dynamic-load prior: a latent force model.

* :mod:`~bwim.estimators.lfm.kernels`: state-space priors of the dynamic load (resonant and band-pass
  modes, Matern 3/2 and 5/2) and their exact discretisation (Van Loan);
* :mod:`~bwim.estimators.lfm.augmented`: the bridge's model with the loads as states;
* :mod:`~bwim.estimators.lfm.smoother`: Kalman filter, smoother, prediction-error likelihood;
* :mod:`~bwim.estimators.lfm.likelihood`: the likelihood as a CasADi graph, fitted by Ipopt;
* :mod:`~bwim.estimators.lfm.estimator`: :func:`identify_lfm`.
"""
