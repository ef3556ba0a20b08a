<scene version="3.0.0">
    <!-- Icosphere with exact normals: the surface is the sphere itself -->
    <default name="spp" value="64"/>
    <default name="resx" value="320"/>
    <default name="resy" value="240"/>
    <default name="shading" value="true"/>
    <default name="method" value="paper"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="3.5, -3.5, 2.2" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <shape type="spherepatch">
        <string name="shading" value="$shading"/>
        <string name="filename" value="meshes/icosphere.ply"/>
        <string name="normals" value="file"/>
        <string name="method" value="$method"/>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.8, 0.3, 0.3"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>

    <!-- floor -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="8"/>
            <translate value="0, 0, -1"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.55, 0.52"/>
        </bsdf>
    </shape>

    <!-- key light: an area light up and to the side -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="1.5"/>
            <lookat origin="3, -4, 5" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="8, 8, 7.6"/>
        </emitter>
    </shape>

    <!-- soft sky -->
    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.27, 0.32"/>
    </emitter>
</scene>
