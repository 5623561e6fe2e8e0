"""Which link, and where: collision isolation and contact-point localisation from the
estimated external torques.

- :mod:`.candidates`: points on the links' collision surfaces (``contact_candidates``);
- :mod:`.localize`: one contact per sample (``localize``);
- :mod:`.filter`: a contact particle filter over a trajectory (``track``, ``FilterParams``);
- :mod:`.pair`: two simultaneous contacts, greedily (``localize_pair``);
- :mod:`.frames`: the wrench in a chosen frame (``wrench_in_frame``);
- :mod:`.scenarios`, :mod:`.truth`: random contacts and their ground truth along runs;
- :mod:`.metrics`: isolation, point and force errors, time to lock on.

(Re-exports for ``from momobs_jax.contact import ...``; no ``__all__``: the API reference
lists the package's names through ``momobs_jax``'s.)
"""

from momobs_jax.contact.candidates import Candidates as Candidates
from momobs_jax.contact.candidates import contact_candidates as contact_candidates
from momobs_jax.contact.filter import FilterParams as FilterParams
from momobs_jax.contact.filter import Track as Track
from momobs_jax.contact.filter import track as track
from momobs_jax.contact.frames import wrench_in_frame as wrench_in_frame
from momobs_jax.contact.localize import Localization as Localization
from momobs_jax.contact.localize import localize as localize
from momobs_jax.contact.metrics import ContactMetrics as ContactMetrics
from momobs_jax.contact.metrics import contact_metrics as contact_metrics
from momobs_jax.contact.metrics import metrics_by_link as metrics_by_link
from momobs_jax.contact.pair import PairLocalization as PairLocalization
from momobs_jax.contact.pair import localize_pair as localize_pair
from momobs_jax.contact.scenarios import ARM7_PUSHED as ARM7_PUSHED
from momobs_jax.contact.scenarios import Contacts as Contacts
from momobs_jax.contact.scenarios import random_contacts as random_contacts
from momobs_jax.contact.truth import ContactRuns as ContactRuns
from momobs_jax.contact.truth import ContactTruth as ContactTruth
from momobs_jax.contact.truth import MujocoContacts as MujocoContacts
from momobs_jax.contact.truth import contact_truth as contact_truth
from momobs_jax.contact.truth import mujoco_contacts as mujoco_contacts
from momobs_jax.contact.truth import simulate_contacts as simulate_contacts
