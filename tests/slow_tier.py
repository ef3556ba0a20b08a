"""The slow tier: the tests that ``scripts/test.sh`` (the README's test command) skips unless
``SPHERE_PATCH_SLOW=1`` (as ``.ci/run`` sets it). conftest.py marks them ``slow``.

The fast tier keeps every module and every property the suite checks: what moves here is a
repetition of a check the fast tier makes once (the same property on more corpus meshes,
more variants or integrators, larger scenes), or a check whose only run is a long one and
whose property a faster test covers as well (named beside it). Nothing here is loosened:
a test in the slow tier is the same test, run by CI.

``SLOW`` maps a node id, or a test's id without its parameters (all of them), to why it is
slow; ``SLOW_MESHES``: corpus meshes whose tests are all slow (their preprocessing is the
cost, paid by the first test that loads them: slowing some of their tests only moves it).
tests/test_scripts.py checks that every entry names a test and that every module keeps a
fast test.
"""

#: Corpus meshes whose every test in test_corpus.py and test_native.py is slow: the largest
#: (stanford_bunny.ply's 69,451 faces take minutes to prepare; cubes29 17k, blub 14k,
#: rounded_cylinder 5.2k, bunny_simple 5.0k, mixed_faring 4.5k, cuboid 4.1k, hexasphere 3.5k),
#: and the two whose rays cost the most Newton work per ray (thingi68254's folding CAD
#: normals, rounded_cube's creases), and avocado.obj (a second open mesh with rims). The fast
#: tier keeps five, every kind of case the corpus tests hold: drop (the needle fan), torus3
#: and noisy_sphere (closed), moebius (non-orientable, mended at the defaults), prout (open,
#: rims); creases: test_robustness.py (fandisk), folds:
#: test_folding_patches_are_those_whose_tangents_turn_over.
#: The six real meshes of the tear repair (suzanne, beetle, cow, alligator, homer,
#: cheburashka) are slow here too: their torn patches and its repair are test_tears.py's,
#: fast, on suzanne.obj.
TEAR_MESHES = ("suzanne.obj", "beetle.obj", "cow.obj", "alligator.obj", "homer.obj",
               "cheburashka.obj")
SLOW_MESHES = ("avocado.obj", "stanford_bunny.ply", "cubes29.obj", "blub.obj", "rounded_cylinder.obj",
               "bunny_simple.obj", "mixed_faring.obj", "cuboid.obj", "hexasphere.obj",
               "thingi68254.stl", "rounded_cube.obj", *TEAR_MESHES)

_CORPUS = "tests/test_corpus.py::"
_CREASES = "(a second preparation of the mesh, at crease_angle 30); fast on "

SLOW = {
    # ---- the corpus at crease_angle 30 -------------------------------------------------
    **{f"{_CORPUS}test_corpus_with_creases_is_finite[{m}]": _CREASES + "noisy_sphere"
       for m in ("drop.obj", "moebius.ply", "prout.obj", "torus3.obj")},
    f"{_CORPUS}test_tessellate_of_a_closed_input_is_watertight[drop.obj]":
        _CREASES + "noisy_sphere, torus3",
    # ---- the corpus sweeps repeated on more of the fast meshes ---------------------------
    **{f"{_CORPUS}test_render_kernel_sees_no_surface_where_there_is_none[{m}]":
       "fast on drop and moebius (where the kernel's false hits were: "
       "test_fixed_kernel_false_hits_stay_fixed)"
       for m in ("avocado.obj", "noisy_sphere.obj", "prout.obj", "torus3.obj")},
    **{f"tests/test_native.py::{t}[{m}]": "fast on drop, moebius and torus3"
       for t in ("test_native_hits_are_the_drjit_kernels_hits",
                 "test_no_transversal_pinholes_on_the_corpus")
       for m in ("avocado.obj", "noisy_sphere.obj", "prout.obj")},
    # ---- the comparison pipeline -------------------------------------------------------
    "tests/test_compare.py::test_writes_every_file_it_promises":
        "every panel of the icosphere at 16 passes (the module's ico_run); the files the "
        "pipeline promises: test_cli_compare",
    "tests/test_compare.py::test_smooth_surface_is_the_sphere_within_noise_and_flat_is_not":
        "ico_run, as above; the smooth surface against the analytic sphere, with the same "
        "statistic's power: test_render.py's test_icosphere_renders_as_the_analytic_sphere",
    # ---- shells at a fixed subdivision on the larger meshes ------------------------------
    **{f"tests/test_hulls.py::test_prisms_contain_their_patches[{m}-{k}]":
       "fast: every mesh at the per-patch choice ([..-None], the shell renders use), and "
       "the fixed k on torus and ico" for m in ("spot", "teapot") for k in (1, 2, 3)},
    # ---- more inputs to the same check ------------------------------------------------
    "tests/test_intersect.py::test_rays_that_say_where_they_leave_from_find_the_same_hits"
    "[teapot]": "fast: [spot]",
    "tests/test_dask.py::test_compare_panels_as_tasks_match_the_single_process":
        "compare's panels as cluster tasks; tasks on the cluster give the single process's "
        "result: test_two_workers_give_the_single_process_image_bit_for_bit",
    # ---- renders repeated on more inputs -----------------------------------------------
    **{f"tests/test_render.py::test_icosphere_renders_as_the_analytic_sphere[{r}-dielectric]":
       "fast: [..-diffuse], [native-roughconductor]; glass on the same icosphere against the "
       "same analytic sphere: test_volpath.py's test_glass_with_a_medium_renders_as_volpath_on_"
       "the_analytic_sphere" for r in ("native", "drjit")},
    "tests/test_render.py::test_icosphere_renders_as_the_analytic_sphere[drjit-roughconductor]":
        "fast: [drjit-diffuse], [native-roughconductor]",
    "tests/test_render.py::test_textures_follow_the_mesh_uvs[drjit-spot]":
        "fast: [drjit-torus], [native-spot]",
    **{f"tests/test_render.py::test_every_scene_loads_and_renders_finite[{x}]":
       "fast: default.xml, icosphere.xml, spot.xml (and torus.xml, cylinder.xml render in "
       "test_scene_renders_as_its_tessellation_under_path, test_cli_compare)"
       for x in ("cone.xml", "cylinder.xml", "teapot.xml", "torus.xml")},
    **{f"tests/test_native.py::test_mitsubas_integrators_render_it_as_its_fine_tessellation"
       f"[integrator{k}]": "direct, volpathmis and prb (16 passes of 16 spp each, as the "
       "others); fast: path, volpath, ptracer, and prb's gradients: "
       "test_prb_gradients_of_the_bsdf_match_finite_differences" for k in (1, 3, 4)},
    "tests/test_native.py::test_far_from_the_origin_nothing_slips[0.0]": "fast: [100000.0]",
    "tests/test_native.py::test_far_from_the_origin_nothing_slips[1000.0]": "fast: [100000.0]",
    "tests/test_robustness.py::test_far_from_the_origin_the_render_kernel_lets_nothing_slip[0.0]":
        "fast: [100000.0]",
    "tests/test_robustness.py::test_far_from_the_origin_the_render_kernel_lets_nothing_slip"
    "[1000.0]": "fast: [100000.0]",
    # ---- the Dr.Jit route's renders (the CUDA variants' integrators): on the CPU variants
    # the native shape is traced by Mitsuba's own integrators (test_native.py, fast) --------
    **{f"tests/test_volpath.py::{t}": "spherepatch_volpath, the CUDA variants' route; fast: "
       "its other variants (test_other_variants) and test_recording's volpath loops; media "
       "through the native shape under Mitsuba's volpath: test_native.py's "
       "test_volpath_renders_its_media_as_the_analytic_spheres"
       for t in ("test_glass_with_a_medium_renders_as_volpath_on_the_analytic_sphere",
                 "test_hide_emitters_and_alpha_as_in_volpath",
                 "test_without_spherepatch_it_renders_as_volpath",
                 "test_exterior_medium_and_the_sensors_medium",
                 "test_null_spherepatch_bounding_a_medium")},
    "tests/test_emitters.py::test_emitting_spherepatch_in_a_fog_under_volpath":
        "spherepatch_volpath, as above; fast: "
        "test_emitting_spherepatch_lights_as_an_emitting_sphere",
    "tests/test_render.py::test_vertex_shading_is_the_blended_vertex_normal":
        "the Dr.Jit route's shading frame; the native shape's: test_native.py",
    "tests/test_tessellated.py::test_tessellated_icosphere_renders_as_the_analytic_sphere"
    "[volpath-absorbing-glass]": "fast: [path-diffuse]; the tessellated mode is a Mitsuba "
        "mesh, volpath through it is Mitsuba's own",
    # ---- long runs whose property a faster test also checks ------------------------------
    "tests/test_tears.py::test_native_shape_traces_the_mended_surface":
        "suzanne.obj's paper surface through both routes; the native shape on mended "
        "surfaces: test_native.py's test_native_hits_are_the_drjit_kernels_hits[moebius.ply] "
        "(5 patches mended at the defaults)",
    "tests/test_robustness.py::test_real_files_load_build_intersect_render[fandisk-30]":
        "fast: [spot-None], [teapot-None]; fandisk's creases: "
        "test_fandisk_creases_are_crack_free_and_flat_faces_flat",
    "tests/test_robustness.py::test_touching_meshes_do_not_leak[True]": "fast: [False]",
    "tests/test_scene_graph.py::test_update_of_a_mesh_without_normals_recomputes_them":
        "fast: test_update_renders_the_changed_scene (update() of the control mesh)",
    "tests/test_intersect.py::test_first_hit_matches_dense_tessellation":
        "the first hit against a 64-segment tessellation; fast: "
        "test_hits_lie_on_their_patch_and_on_the_ray, test_sphere_million_rays",
    "tests/test_robustness.py::test_random_meshes_intersect_without_nan":
        "fast: test_random_meshes_never_nan",
    "tests/test_robustness.py::test_open_boundaries_are_well_defined":
        "fast: test_corpus.py's test_numpy_api_surface_ends_at_the_rim (prout, avocado)",
    "tests/test_robustness.py::test_fandisk_has_no_pinholes":
        "fast: the corpus pinhole tests; fandisk's creases: "
        "test_fandisk_creases_are_crack_free_and_flat_faces_flat",
    "tests/test_robustness.py::test_real_files_load_build_intersect_render[teapot-None]":
        "fast: [spot-None]",
    "tests/test_hulls.py::test_folding_patches_of_a_real_mesh_lie_inside_their_prisms":
        "fast: test_prisms_contain_their_patches on every mesh at the defaults, and "
        "test_corpus.py's test_drop_tip_surface_lies_inside_its_own_shell",
    **{f"tests/test_tessellated.py::test_every_triangle_is_within_max_error[{x}]":
       "fast: [torus-0.001], [spot-0.001], [ico-gouraud-0.0001]"
       for x in ("fandisk-creases-0.001", "torus-0.0001")},
    "tests/test_native.py::test_no_transversal_pinholes_on_the_corpus[drop.obj]":
        "fast on moebius and torus3",
    "tests/test_corpus.py::test_corpus_pinholes_numpy_api[avocado.obj]":
        "fast on drop, moebius, noisy_sphere, prout and torus3",
    "tests/test_recording.py::test_every_loop_is_recorded_once_per_render_call[volpath-hide]":
        "fast: [path-hide], [volpath-medium]",
    # ---- regression rays: the rays that leaked, or were seen wrong, before a fix (each
    # list in test_corpus.py says which fix); fast: the corpus sweeps of the same APIs on
    # the fast meshes, with fresh rays -------------------------------------------------
    **{f"{_CORPUS}{t}": "a fixed leak's rays; fast: the sweeps test_corpus_pinholes_numpy_api, "
       "test_corpus_pinholes_render_kernel, test_render_kernel_sees_no_surface_where_there_is_none"
       for t in ("test_fixed_api_leaks_stay_fixed", "test_fixed_api_leaks_22d_stay_fixed",
                 "test_fixed_kernel_false_hits_stay_fixed",
                 "test_fixed_grazing_depth_errors_stay_fixed",
                 "test_fixed_kernel_edge_leaks_stay_fixed",
                 "test_fixed_kernel_rim_leaks_22i_stay_fixed",
                 "test_fixed_api_leaks_22g_stay_fixed", "test_fixed_kernel_leaks_22g_stay_fixed",
                 "test_fixed_api_leaks_22h_stay_fixed", "test_fixed_api_leaks_22f_stay_fixed",
                 "test_fixed_kernel_leaks_22f_stay_fixed",
                 "test_rays_that_needed_the_seeds_or_the_bracket_hit_hard_patches",
                 "test_fixed_leaks_22l_stay_fixed", "test_fixed_leaks_22m_stay_fixed",
                 "test_grazing_rays_that_needed_the_seeds_or_the_bracket_stay_fixed")},
    "tests/test_hulls.py::test_prisms_contain_their_patches[spot-None]":
        "fast: [teapot-None] (three patches mended), [torus-None], [ico-None]",
    "tests/test_native.py::test_native_hits_are_the_drjit_kernels_hits[drop.obj]":
        "fast on moebius and torus3",
    "tests/test_tessellated.py::test_torn_surface_refused_at_load":
        "fast: test_torn_surface_is_refused_with_the_patches_named, and test_tears.py's "
        "test_tessellated_mode_loads_the_mended_mesh_and_refuses_the_torn_one",
    "tests/test_robustness.py::test_hostile_geometry_is_repaired_with_a_warning[normals_random]":
        "fast: the other hostile inputs ([degenerate], [needle], ...)",
    "tests/test_scene_graph.py::test_default_bsdf_is_mitsubas_diffuse":
        "a scene without a BSDF; the native shape is a Mitsuba shape, whose base class "
        "gives it Mitsuba's default; fast: test_claims.py's "
        "test_a_scene_s_shape_carries_the_user_s_bsdf_on_a_triangle_no_ray_meets",
    "tests/test_robustness.py::test_cone_apex_no_crack_and_straight_slant_edges":
        "fast: test_accuracy.py's test_cone_apex_normals",
    "tests/test_hulls.py::test_prisms_contain_their_patches[teapot-None]":
        "fast: [torus-None], [ico-None]; the corpus meshes' prisms: the native pinhole "
        "sweep (test_native.py, fast on torus3), which a prism missing its surface fails",
    "tests/test_robustness.py::test_hostile_geometry_is_repaired_with_a_warning[needle]":
        "fast: the other hostile inputs ([degenerate], ...)",
    "tests/test_native.py::test_no_transversal_pinholes_on_the_corpus[moebius.ply]":
        "fast on torus3; moebius's mended surface through the native shape: "
        "test_native_hits_are_the_drjit_kernels_hits[moebius.ply]",
    **{f"{_CORPUS}{t}[moebius.ply]": "fast on drop, noisy_sphere, prout and torus3"
       for t in ("test_corpus_pinholes_numpy_api", "test_corpus_pinholes_render_kernel",
                 "test_render_kernel_sees_no_surface_where_there_is_none")},
}


def is_slow(nodeid):
    """Whether the test of ``nodeid`` (``tests/test_x.py::test_y[param]``) is in the slow
    tier."""
    base, _, params = nodeid.partition("[")
    if nodeid in SLOW or base in SLOW:
        return True
    return (base.startswith((_CORPUS, "tests/test_native.py::"))
            and any(m in params for m in SLOW_MESHES))
