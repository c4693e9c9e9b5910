"""One run of a scenario: the skeleton (:mod:`.run`), the mobile planning wiring
(:mod:`.mobile`) and closed loop (:mod:`.execute`), the arm planning wiring (:mod:`.arm`).
The robot families (:mod:`cbfrrt.experiments.families`) call these."""
