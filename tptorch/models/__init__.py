"""Trajectory and condition models: TP-GMM, TP-HSMM (and its temporal part, hsmm), preconditions and
effects; a GMM with the scikit-learn interface and Gaussian mixture regression."""

from .conditions import CONDITION_REGULARIZATION, EffectModel, PreconditionModel, TaskParameterizedGaussians
from .tp_gmm import REGULARIZATION, TPGMM, TPGMMParameters, e_step, m_step
from .tp_hsmm import TPHSMM
from .gmm import GMM
from .gmr import GMR, GMRResult, condition
