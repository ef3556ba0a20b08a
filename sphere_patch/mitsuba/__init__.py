"""The Mitsuba glue: the ``spherepatch`` shape (:mod:`.shape`, its properties
:mod:`.shape_props`, :mod:`.properties`, :mod:`.loaders`; the native shape's Python side
:mod:`.native_shape`, :mod:`.native_records`, whose C++ plugin is :mod:`sphere_patch.native`),
the scene checks (:mod:`.checks`), the query layer and the integrators (:mod:`.query`,
:mod:`.integrator`, :mod:`.volpath`, :mod:`.aov`, :mod:`.emission`), and their registration
(:mod:`.plugins`, which fills :mod:`.registry`). Imports the trace, mesh and surface layers
and the base modules only (docs/layout.md)."""
