# No logger: nothing but the run folder's files (results, summary, figures, train.log).
backend: ""
