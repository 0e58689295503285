using System;
using System.Collections.Generic;
using System.Globalization;
using System.Linq;
using System.Text.RegularExpressions;
using Newtonsoft.Json.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Interprets the JSON Schema subset the protocol's schemas use, with the same rules as
    /// fastjsonschema on the Python side (an integral float counts as an integer, booleans are not
    /// numbers, string lengths count code points, `$` anchors only at the very end). The schemas
    /// themselves come from <see cref="MessageSchemas"/>, generated from protocols/schemas/, so the
    /// two sides accept and reject the same payloads. An unknown keyword fails at compile time:
    /// a schema change that needs new validator code cannot slip through unnoticed.
    /// </summary>
    public sealed class SchemaValidator
    {
        private static readonly HashSet<string> Annotations = new HashSet<string>
        {
            "description", "title", "$schema", "$id", "examples", "$defs",
        };

        private readonly Node _root;
        private readonly Dictionary<string, Node> _defs = new Dictionary<string, Node>();

        private SchemaValidator(JObject schema)
        {
            var defs = schema["$defs"] as JObject;
            if (defs != null)
                foreach (var def in defs.Properties())
                    _defs[def.Name] = Compile((JObject)def.Value, "#/$defs/" + def.Name);
            _root = Compile(schema, "#");
        }

        /// <summary>Compile a schema given as JSON text.</summary>
        public static SchemaValidator Compile(string schemaJson)
        {
            return new SchemaValidator(JObject.Parse(schemaJson));
        }

        /// <summary>Null when <paramref name="value"/> is valid, else what is wrong and where (`name` is the root's name).</summary>
        public string Check(JToken value, string name)
        {
            return Check(_root, value, name);
        }

        private sealed class Node
        {
            public string Ref;
            public string[] Types;
            public List<JToken> Enum;
            public double? Minimum, Maximum, ExclusiveMinimum;
            public JValue MultipleOf;
            public int? MinLength, MaxLength, MinItems, MaxItems, MaxProperties;
            public Regex Pattern;
            public string PatternText;
            public Node Items;
            public List<KeyValuePair<string, Node>> Properties;
            public string[] Required;
            public bool NoAdditional;
            public Node Additional;
            public List<Node> OneOf;
        }

        private Node Compile(JObject schema, string where)
        {
            var n = new Node();
            foreach (var prop in schema.Properties())
            {
                JToken v = prop.Value;
                switch (prop.Name)
                {
                    case "$ref":
                        string r = (string)v;
                        if (!r.StartsWith("#/$defs/", StringComparison.Ordinal))
                            throw new ArgumentException(where + ": only #/$defs/ references are supported, got " + r);
                        n.Ref = r.Substring("#/$defs/".Length);
                        break;
                    case "type":
                        n.Types = v.Type == JTokenType.Array ? v.Select(t => (string)t).ToArray() : new[] { (string)v };
                        break;
                    case "enum": n.Enum = v.ToList(); break;
                    case "minimum": n.Minimum = (double)v; break;
                    case "maximum": n.Maximum = (double)v; break;
                    case "exclusiveMinimum": n.ExclusiveMinimum = (double)v; break;
                    case "multipleOf": n.MultipleOf = (JValue)v; break;
                    case "minLength": n.MinLength = (int)v; break;
                    case "maxLength": n.MaxLength = (int)v; break;
                    case "minItems": n.MinItems = (int)v; break;
                    case "maxItems": n.MaxItems = (int)v; break;
                    case "maxProperties": n.MaxProperties = (int)v; break;
                    case "pattern":
                        n.PatternText = (string)v;
                        n.Pattern = new Regex(EndAnchorOnly(n.PatternText), RegexOptions.CultureInvariant);
                        break;
                    case "items": n.Items = Compile((JObject)v, where + "/items"); break;
                    case "properties":
                        n.Properties = ((JObject)v).Properties()
                            .Select(p => new KeyValuePair<string, Node>(p.Name, Compile((JObject)p.Value, where + "/properties/" + p.Name)))
                            .ToList();
                        break;
                    case "required": n.Required = v.Select(t => (string)t).ToArray(); break;
                    case "additionalProperties":
                        if (v.Type == JTokenType.Boolean)
                            n.NoAdditional = !(bool)v;
                        else
                            n.Additional = Compile((JObject)v, where + "/additionalProperties");
                        break;
                    case "oneOf":
                        n.OneOf = v.Select((t, i) => Compile((JObject)t, where + "/oneOf/" + i)).ToList();
                        break;
                    default:
                        if (!Annotations.Contains(prop.Name) && !prop.Name.StartsWith("x-", StringComparison.Ordinal))
                            throw new ArgumentException(where + ": unsupported schema keyword " + prop.Name);
                        break;
                }
            }
            return n;
        }

        /// <summary>Python's fastjsonschema treats a final `$` as end of string; .NET's `$` also matches before a final newline.</summary>
        private static string EndAnchorOnly(string pattern)
        {
            if (pattern.EndsWith("$", StringComparison.Ordinal) && !pattern.EndsWith("\\$", StringComparison.Ordinal))
                return pattern.Substring(0, pattern.Length - 1) + "\\z";
            return pattern;
        }

        private static bool IsInteger(JToken v)
        {
            if (v.Type == JTokenType.Integer)
                return true;
            if (v.Type != JTokenType.Float)
                return false;
            double d = (double)v;
            return !double.IsInfinity(d) && Math.Floor(d) == d;
        }

        private static bool IsNumber(JToken v)
        {
            return v.Type == JTokenType.Integer || v.Type == JTokenType.Float;
        }

        private static bool HasType(JToken v, string type)
        {
            switch (type)
            {
                case "null": return v.Type == JTokenType.Null;
                case "boolean": return v.Type == JTokenType.Boolean;
                case "integer": return IsInteger(v);
                case "number": return IsNumber(v);
                case "string": return v.Type == JTokenType.String;
                case "array": return v.Type == JTokenType.Array;
                case "object": return v.Type == JTokenType.Object;
                default: throw new ArgumentException("unsupported type " + type);
            }
        }

        private static int CodePoints(string s)
        {
            int n = 0;
            for (int i = 0; i < s.Length; i++)
            {
                if (char.IsHighSurrogate(s[i]) && i + 1 < s.Length && char.IsLowSurrogate(s[i + 1]))
                    i++;
                n++;
            }
            return n;
        }

        private static string Show(JToken v)
        {
            string text = v.ToString(Newtonsoft.Json.Formatting.None);
            return text.Length > 40 ? text.Substring(0, 40) + "..." : text;
        }

        private static bool IsMultiple(JToken v, JValue m)
        {
            if (v.Type == JTokenType.Integer && m.Type == JTokenType.Integer)
                return (long)v % (long)m == 0;
            decimal q = Convert.ToDecimal((double)v, CultureInfo.InvariantCulture)
                        / Convert.ToDecimal((double)m, CultureInfo.InvariantCulture);
            return decimal.Truncate(q) == q;
        }

        private string Check(Node n, JToken v, string path)
        {
            if (n.Ref != null)
            {
                Node target;
                if (!_defs.TryGetValue(n.Ref, out target))
                    throw new ArgumentException("unresolved reference #/$defs/" + n.Ref);
                string err = Check(target, v, path);
                if (err != null)
                    return err;
            }
            if (n.Types != null && !n.Types.Any(t => HasType(v, t)))
                return path + " must be " + string.Join(" or ", n.Types) + " (got " + Show(v) + ")";
            if (n.Enum != null && !n.Enum.Any(e => JToken.DeepEquals(e, v)))
                return path + " must be one of " + string.Join(", ", n.Enum.Select(Show).ToArray()) + " (got " + Show(v) + ")";
            if (IsNumber(v))
            {
                double d = (double)v;
                if (n.Minimum.HasValue && d < n.Minimum.Value)
                    return path + " must be >= " + n.Minimum.Value.ToString(CultureInfo.InvariantCulture) + " (got " + Show(v) + ")";
                if (n.Maximum.HasValue && d > n.Maximum.Value)
                    return path + " must be <= " + n.Maximum.Value.ToString(CultureInfo.InvariantCulture) + " (got " + Show(v) + ")";
                if (n.ExclusiveMinimum.HasValue && d <= n.ExclusiveMinimum.Value)
                    return path + " must be > " + n.ExclusiveMinimum.Value.ToString(CultureInfo.InvariantCulture) + " (got " + Show(v) + ")";
                if (n.MultipleOf != null && !IsMultiple(v, n.MultipleOf))
                    return path + " must be a multiple of " + Show(n.MultipleOf) + " (got " + Show(v) + ")";
            }
            if (v.Type == JTokenType.String)
            {
                string s = (string)v;
                int len = CodePoints(s);
                if (n.MinLength.HasValue && len < n.MinLength.Value)
                    return path + " must be at least " + n.MinLength.Value + " characters";
                if (n.MaxLength.HasValue && len > n.MaxLength.Value)
                    return path + " must be at most " + n.MaxLength.Value + " characters";
                if (n.Pattern != null && !n.Pattern.IsMatch(s))
                    return path + " must match " + n.PatternText + " (got " + Show(v) + ")";
            }
            if (v.Type == JTokenType.Array)
            {
                var arr = (JArray)v;
                if (n.MinItems.HasValue && arr.Count < n.MinItems.Value)
                    return path + " must have at least " + n.MinItems.Value + " items";
                if (n.MaxItems.HasValue && arr.Count > n.MaxItems.Value)
                    return path + " must have at most " + n.MaxItems.Value + " items";
                if (n.Items != null)
                    for (int i = 0; i < arr.Count; i++)
                    {
                        string err = Check(n.Items, arr[i], path + "[" + i + "]");
                        if (err != null)
                            return err;
                    }
            }
            if (v.Type == JTokenType.Object)
            {
                string err = CheckObject(n, (JObject)v, path);
                if (err != null)
                    return err;
            }
            if (n.OneOf != null)
            {
                int matches = n.OneOf.Count(o => Check(o, v, path) == null);
                if (matches != 1)
                    return path + " must match exactly one of " + n.OneOf.Count + " alternatives (matches " + matches + ")";
            }
            return null;
        }

        private string CheckObject(Node n, JObject obj, string path)
        {
            if (n.MaxProperties.HasValue && obj.Count > n.MaxProperties.Value)
                return path + " must have at most " + n.MaxProperties.Value + " properties";
            if (n.Required != null)
                foreach (string name in n.Required)
                    if (obj.Property(name) == null)
                        return path + " must contain " + name;
            foreach (var prop in obj.Properties())
            {
                Node sub = null;
                if (n.Properties != null)
                    foreach (var kv in n.Properties)
                        if (kv.Key == prop.Name)
                            sub = kv.Value;
                if (sub == null)
                {
                    if (n.NoAdditional)
                        return path + " must not contain " + prop.Name;
                    sub = n.Additional;
                }
                if (sub != null)
                {
                    string err = Check(sub, prop.Value, path + "." + prop.Name);
                    if (err != null)
                        return err;
                }
            }
            return null;
        }
    }
}
