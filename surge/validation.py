"""The argument checkers of every public entry point (model, trainer, command line), one per concept.

``positive(name, value)``, ``integer_at_least(name, value, minimum)``, ``boolean(name, value)``,
``choice(name, value, allowed)``, ``in_range(name, value, low, high, inclusive=...)``, ``sequence``,
``interval``, ``mapping``, ... return the value normalised or raise :class:`InvalidValue` /
:class:`InvalidType` (``ValueError`` / ``TypeError``, both :class:`InvalidArgument`) naming the
argument, the value and what is allowed. ``argument_type(check, ...)`` makes one an argparse ``type=``.

They are implemented in ``surge_ops._validation`` so that the ops share them; this module is their
name for ``surge``.
"""

from surge_ops._validation import (  # noqa: F401
    InvalidArgument,
    InvalidType,
    InvalidValue,
    __all__,
    argument_type,
    at_least,
    boolean,
    choice,
    in_range,
    integer,
    integer_at_least,
    interval,
    keywords,
    mapping,
    non_negative,
    optional,
    positive,
    real,
    sequence,
    show,
    string,
)
