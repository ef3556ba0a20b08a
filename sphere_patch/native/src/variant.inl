/*
    variant.inl -- one variant of the shape (SP_VARIANT_NAME, SP_FLOAT, SP_SPECTRUM are set
    by the translation unit that CMakeLists.txt writes for it).
*/
#include "shape.h"

NAMESPACE_BEGIN(mitsuba)
#define SP_CAT2(a, b) a##b
#define SP_CAT(a, b) SP_CAT2(a, b)

void SP_CAT(spherepatch_register_, SP_VARIANT_NAME)(PluginRegisterFn fn, std::string_view id) {
    using Shape_ = SpherePatchNative<SP_FLOAT, SP_SPECTRUM>;
    fn(id, Shape_::Variant, Shape_::Type,
       [](void *, const Properties &p) -> ref<Object> { return new Shape_(p); });
}
NAMESPACE_END(mitsuba)
