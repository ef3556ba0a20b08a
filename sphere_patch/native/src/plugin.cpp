/*
    plugin.cpp -- the entry point Mitsuba's plugin manager calls: registers the shape for
    the variants this library was compiled for (one translation unit each, variant.inl),
    instead of MI_EXPORT_PLUGIN's all 13 (56 s and 0.75 GB of compiler memory).
*/
#include <mitsuba/core/object.h>

NAMESPACE_BEGIN(mitsuba)
#define SP_VARIANT(name) void spherepatch_register_##name(PluginRegisterFn fn, std::string_view id);
#include "variants.inc"
#undef SP_VARIANT
NAMESPACE_END(mitsuba)

extern "C" MI_EXPORT void init_plugin(std::string_view name, mitsuba::PluginRegisterFn fn) {
#define SP_VARIANT(variant) mitsuba::spherepatch_register_##variant(fn, name);
#include "variants.inc"
#undef SP_VARIANT
}

/// The versions this library was built against, checked at load (sphere_patch/native).
extern "C" MI_EXPORT const char *spherepatch_build_info() {
    return SP_BUILD_INFO;
}
