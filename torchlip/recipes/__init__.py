"""The shipped recipes: TOML configs that ``train.py --config NAME`` and :func:`torchlip.train` find by name
(:func:`torchlip.config.recipe_names`). ``default`` is the seed's HMM system on the built-in demo corpus;
``stem-e2va`` and ``generic`` the label-free ensemble for real recordings; ``neural`` and ``bilstm`` the neural
models; ``2vis``, ``svis``, ``pbvis``, ``phone`` the default recipe on the seed's other unit inventories;
``stem-e2va-units``, ``stem-e2va-phones`` and ``mocha`` the HMM recipe on the real corpora."""
