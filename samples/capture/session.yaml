# Session fields for `pokenet capture record --session`; flags override them, and the object
# id, category and instance come from `--object` when they are not given here.
operator: ana
extra:
  lighting: window
  room: lab-2
