"""The built-in survey: a synthetic aerial survey with known truth, rendered
by Tiepoint itself (:mod:`.render`), and the demo that runs the experiment
on it (:mod:`.demo`)."""
