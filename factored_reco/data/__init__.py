"""Data: expert transitions, their file formats, and how they are collected.

- :mod:`~factored_reco.data.dataset`: :class:`Dataset`, the transitions of one
  model (``.npz``, ``.csv``), checked row by row;
- :mod:`~factored_reco.data.abstract`: :class:`AbstractData`, one abstraction's view;
- :mod:`~factored_reco.data.failures`: the one definition of a failure step
  (:func:`failure_steps`: the ``failed`` column, the model's ``[failure]``, or
  the default rule);
- :mod:`~factored_reco.data.csv_format`, :mod:`~factored_reco.data.npz`: the two file formats;
- :mod:`~factored_reco.data.minari_io`: exchange with Minari data sets;
- :mod:`~factored_reco.data.archive`: the one archive format every saved object uses;
- :mod:`~factored_reco.data.collection`: rollouts of an expert in the model's
  environment (:func:`collect`);
- :mod:`~factored_reco.data.generators`: model files of generated domains, with data.

Imports the model, the environments and the experts; nothing above them.
"""
